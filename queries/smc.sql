-- Statistical model checking (racelog eval --precision EPS --confidence KAPPA): per run,
-- agent and setting (and start cell, cell_x and cell_y, with --per-cell; NULL without),
-- the goal and crash rates over the episodes the bound asked for; each lies within
-- `precision` of its probability with probability at least `confidence` (goal_lo ..
-- goal_hi, clipped to [0, 1]). Runs without --precision have no rows here.
WITH rates AS (
    SELECT e.run_id, e.agent, e.setting,
           CASE WHEN m.smc.per_cell THEN e.start_x END AS cell_x,
           CASE WHEN m.smc.per_cell THEN e.start_y END AS cell_y,
           any_value(m.smc) AS smc, count(*) AS n,
           count(*) FILTER (e.outcome = 'goal') / count(*) AS goal_rate,
           count(*) FILTER (e.outcome = 'crash') / count(*) AS crash_rate
    FROM episodes e
    JOIN runs m USING (run_id)
    WHERE e.phase = 'eval' AND m.smc IS NOT NULL
    GROUP BY ALL
)
SELECT run_id, agent, setting, cell_x, cell_y, n AS episodes,
       smc.precision AS precision, smc.confidence AS confidence, smc.bound AS bound,
       goal_rate,
       greatest(0.0, goal_rate - smc.precision) AS goal_lo,
       least(1.0, goal_rate + smc.precision) AS goal_hi,
       crash_rate,
       greatest(0.0, crash_rate - smc.precision) AS crash_lo,
       least(1.0, crash_rate + smc.precision) AS crash_hi
FROM rates
ORDER BY run_id, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting, cell_y, cell_x;  -- the paper's order
