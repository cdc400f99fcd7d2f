"""The store: the data contract (schemas), runs and manifests, the writer process, the
recorder, studies, the MCAP codec and the queries (the one door to DuckDB)."""
