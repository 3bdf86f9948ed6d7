"""What every room shares: error base classes (:mod:`common.errors`), file helpers (atomic
writes, versioned JSON, CSV reading: :mod:`common.files`) and small geometry
(:mod:`common.geometry`). It imports no other package of the project (the bottom layer)."""
