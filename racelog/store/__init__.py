"""The store: the data contract (schemas), runs and manifests, the writer process, the
recorder, studies, the MCAP codec and the queries (the one door to DuckDB)."""

RUN_KINDS = ("dqn", "lr", "lda", "mlp", "dagger", "eval")  # run.json's "kind"
RUN_STATUSES = ("running", "finished", "interrupted", "failed", "corrupt")  # as `runs` shows them
