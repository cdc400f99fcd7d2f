-- Where a DQN run's `best` agent stands among its checkpoints, exactly: per run and per
-- setting of its exact curve (metrics exact_goal_SETTING: the online network's exact goal
-- probability at every checkpoint), `best`'s exact goal probability (table exact), its
-- rank among the checkpoints (1: none is higher), the exactly best checkpoint (its
-- episode and goal probability) and the gap from `best` to it (negative: `best` is above
-- every checkpoint).
WITH curve AS (
    SELECT run_id, replace(metric, 'exact_goal_', '') AS setting, "index" AS episode, value
    FROM metrics
    WHERE metric LIKE 'exact_goal_%'
), best AS (
    SELECT run_id, setting, sum(weight * p_goal) / sum(weight) AS p_goal
    FROM exact
    WHERE agent = run_id || ':best'  -- the run's own `best`, as its evaluation names it
    GROUP BY ALL
)
SELECT b.run_id, b.setting, b.p_goal AS best_p_goal, count(*) AS checkpoints,
       1 + count(*) FILTER (c.value > b.p_goal + 1e-12) AS best_rank,
       arg_max(c.episode, c.value) AS top_episode,
       max(c.value) AS top_p_goal,
       max(c.value) - b.p_goal AS gap
FROM best b
JOIN curve c USING (run_id, setting)
GROUP BY b.run_id, b.setting, b.p_goal
ORDER BY b.run_id, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], b.setting), b.setting;  -- the paper's order
