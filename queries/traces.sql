-- Step by step, one evaluation episode per deterministic setting for every agent: the first
-- episode whose optimal (expert) race is at least as long as 3 in 4 of the expert's races
-- among the first 1000 episodes. Under common random numbers every agent starts that episode
-- in the same initial state (the paper's Figure 6).
WITH expert AS (
    SELECT run_id, setting, episode, steps FROM episodes
    WHERE phase = 'eval' AND agent = 'expert' AND setting LIKE '%-D'
      AND outcome = 'goal' AND episode < 1000
), cut AS (
    SELECT run_id, setting, quantile_disc(steps, 0.75) AS steps FROM expert GROUP BY ALL
), pick AS (
    SELECT e.run_id, e.setting, min(e.episode) AS episode
    FROM expert e JOIN cut c ON e.run_id = c.run_id AND e.setting = c.setting
    WHERE e.steps >= c.steps
    GROUP BY ALL
)
SELECT s.run_id, s.agent, s.setting, s.episode, s.step, s.x, s.y, s.next_x, s.next_y, s.outcome
FROM steps s JOIN pick p ON s.run_id = p.run_id AND s.setting = p.setting AND s.episode = p.episode
WHERE s.phase = 'eval'
ORDER BY s.run_id, s.agent, s.setting, s.step;
