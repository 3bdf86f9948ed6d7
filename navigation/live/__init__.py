"""Live navigation: the watchdog's state machine and its events, guidance of the robot's tube
(docs/layout.md)."""
