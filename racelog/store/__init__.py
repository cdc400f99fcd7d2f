"""The store: the data contract (schemas), runs and manifests, the writer process, the
recorder, studies, the MCAP codec and the queries (the one door to DuckDB)."""

# run.json's "kind" (gym: a loop recorded by RecordEpisodes, which may name its own)
RUN_KINDS = ("dqn", "lr", "lda", "mlp", "dagger", "sb3", "eval", "gym")
RUN_STATUSES = ("running", "finished", "interrupted", "failed", "corrupt")  # as `runs` shows them
