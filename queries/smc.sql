-- Statistical model checking (racelog eval --precision EPS --confidence KAPPA): per run,
-- agent and setting, the goal and crash rates over the episodes the bound asked for;
-- each lies within `precision` of its probability with probability at least
-- `confidence` (goal_lo .. goal_hi, clipped to [0, 1]). Runs without --precision have
-- no rows here.
WITH rates AS (
    SELECT run_id, agent, setting, count(*) AS n,
           count(*) FILTER (outcome = 'goal') / count(*) AS goal_rate,
           count(*) FILTER (outcome = 'crash') / count(*) AS crash_rate
    FROM episodes
    WHERE phase = 'eval'
    GROUP BY ALL
)
SELECT r.run_id, r.agent, r.setting, r.n AS episodes,
       m.smc.precision AS precision, m.smc.confidence AS confidence, m.smc.bound AS bound,
       r.goal_rate,
       greatest(0.0, r.goal_rate - m.smc.precision) AS goal_lo,
       least(1.0, r.goal_rate + m.smc.precision) AS goal_hi,
       r.crash_rate,
       greatest(0.0, r.crash_rate - m.smc.precision) AS crash_lo,
       least(1.0, r.crash_rate + m.smc.precision) AS crash_hi
FROM rates r
JOIN runs m USING (run_id)
WHERE m.smc IS NOT NULL
ORDER BY r.run_id, r.agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], r.setting), r.setting;  -- the paper's order
