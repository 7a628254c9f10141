"""Many jobs: batch calibration and the engines (local process pool, Dask)."""
