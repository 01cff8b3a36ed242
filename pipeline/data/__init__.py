"""Files in, arrays out: the Parquet dataset format, sensor noise, MCAP logs and Gymnasium.

Nothing here needs Hydra or the stage cache: `pipeline.data.dataset.read_dataset(path).arrays()`
gives exactly the arrays `lwlspi.LWLSPI.fit` takes.
"""
