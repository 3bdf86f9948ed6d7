"""Planning: a vertebra's frame, the pedicle corridor, screw sizing and breach margins, the
automatic plan, label maps and levels (docs/layout.md)."""
