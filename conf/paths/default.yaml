# Every output lives under paths.out (default: the project root). Code gets paths from pipeline/paths.py.
out: ${lwlspi_root:}
cache: ${paths.out}/.cache        # content-addressed stage outputs
datasets: ${paths.out}/datasets   # generated data sets (hard links into the cache)
reports: ${paths.out}/reports     # reports/latest/<name>/: the latest summary per task or experiment
runs: ${paths.out}/runs           # the run table runs.parquet
