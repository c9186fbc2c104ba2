"""Training campaigns (design §1, §3): parameter drawing (``campaign``), the resumable zarr store
(``store``), parallel generation on Dask (``generate``), the torch ``Dataset`` of training
samples (``samples``), campaign sizes (``presets``) and the ``aoc dataset`` / ``dataset-info`` /
``bench dataset`` commands. Submodules are imported on demand (torch and Dask are heavy)."""
