-- racelog's own: the agents of a run's episodes (in the phase given, or every phase), how
-- a replay resolves --agent NAME to the run's RUN_ID:NAME and lists what it has.
SELECT DISTINCT agent FROM episodes
WHERE $phase::VARCHAR IS NULL OR phase = $phase
ORDER BY agent;
