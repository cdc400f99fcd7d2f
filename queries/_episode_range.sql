-- racelog's own: the episode numbers there are, for the error of a replay that matched none.
SELECT min(episode) AS lo, max(episode) AS hi, count(*) AS n
FROM episodes
WHERE ($phase::VARCHAR IS NULL OR phase = $phase)
  AND ($agent::VARCHAR IS NULL OR agent = $agent)
  AND ($setting::VARCHAR IS NULL OR setting = $setting);
