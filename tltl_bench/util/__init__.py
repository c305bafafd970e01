"""What every layer of the package may use: the lazy fields of a result (`lazy`) and the helpers of
the compiled (numba) loops and the choice of route by device (`compiled`), and the count of host round
trips (`syncs`). Nothing here imports another part of the package."""
