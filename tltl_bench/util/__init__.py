"""What every layer of the package may use: the lazy fields of a result (`lazy`) and the helpers of
the compiled (numba) loops (`compiled`). Nothing here imports another part of the package."""
