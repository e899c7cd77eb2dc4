"""The stated bounds on inputs (docs/guarantees.md), in one module that imports nothing, so
the command line can check its options against them without importing torch."""

__all__ = ["MAX_CONTEXTS", "MAX_DRAWS", "MAX_GRID", "MAX_SEED", "MAX_STEPS", "MAX_TRACKS"]

MAX_STEPS = 100_000  # points of one trajectory or history (simulated, imported or asked)
MAX_TRACKS = 1_000_000  # tracks of one streaming filter (about 2 KB each: 2 GB)
MAX_DRAWS = 10_000_000  # draws of one sampling call, over the whole batch
MAX_GRID = 4096  # points per side of a belief's density grid (16.8 million points)
MAX_CONTEXTS = 10_000_000  # contexts of one belief (its batch)
MAX_SEED = 2**63 - 1  # the largest seed (a signed 64-bit integer: torch, numpy)
