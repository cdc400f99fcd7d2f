-- racelog's own: the final evaluations of several studies of one design, one per seed (the
-- runs in view): per agent and setting each seed's goal and crash rate, their mean across
-- seeds and its 95% t-interval (cut to [0, 1]), the worst and best seed. An agent saved in
-- a run (RUN_ID:best) counts by its name (best). Over the per-setting evaluations
-- (STUDY-eval-paper) the agent METHOD.SETTING, a method's best candidate for SETTING,
-- counts only in SETTING and as METHOD. goal_seeds: each seed's goal rate, in run order.
WITH named AS (
    SELECT run_id, regexp_replace(agent, '^[^:]*:', '') AS agent, setting, outcome
    FROM episodes WHERE phase = 'eval'
), per_seed AS (
    SELECT run_id,
           CASE WHEN per_setting THEN regexp_replace(agent, '\.[^.]*$', '') ELSE agent END
               AS agent,
           setting,
           avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate,
           avg(CASE WHEN outcome = 'crash' THEN 1.0 ELSE 0.0 END) AS crash_rate
    FROM (SELECT *, regexp_matches(agent, '\.[NR]S-[ZR]V-[DN]$') AS per_setting FROM named)
    WHERE NOT per_setting OR ends_with(agent, '.' || setting)
    GROUP BY ALL
), grouped AS (
    SELECT agent, setting, count(*) AS seeds,
           avg(goal_rate) AS goal_mean, stddev_samp(goal_rate) AS goal_sd,
           min(goal_rate) AS goal_worst, max(goal_rate) AS goal_best,
           avg(crash_rate) AS crash_mean,
           list(round(goal_rate, 4) ORDER BY run_id) AS goal_seeds
    FROM per_seed GROUP BY ALL
), t975 AS (  -- Student's t, 97.5% quantile, by degrees of freedom
    SELECT unnest(range(1, 11)) AS df,
           unnest([12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228]) AS t
)
SELECT g.agent, g.setting, g.seeds, g.goal_mean,
       CASE WHEN g.seeds > 1 THEN greatest(0.0, g.goal_mean - coalesce(t.t, 1.96) * g.goal_sd
            / sqrt(g.seeds)) END AS goal_lo,  -- over one seed the interval is undefined
       CASE WHEN g.seeds > 1 THEN least(1.0, g.goal_mean + coalesce(t.t, 1.96) * g.goal_sd
            / sqrt(g.seeds)) END AS goal_hi,
       g.goal_worst, g.goal_best, g.crash_mean, g.goal_seeds
FROM grouped g LEFT JOIN t975 t ON t.df = g.seeds - 1
ORDER BY list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], g.setting), g.setting, g.agent;
