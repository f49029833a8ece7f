"""The on-disk dataset: manifest, sharded Parquet shapes/failures tables, reader."""
