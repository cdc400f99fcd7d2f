-- Goal rate from each start cell of the zero-velocity evaluation episodes, per agent and setting
-- (the per-cell map of deep statistical model checking).
SELECT run_id, agent, setting, start_x, start_y, count(*) AS n,
       avg(CASE WHEN outcome = 'goal' THEN 1.0 ELSE 0.0 END) AS goal_rate
FROM episodes
WHERE phase = 'eval' AND start_vx = 0 AND start_vy = 0
GROUP BY run_id, agent, setting, start_x, start_y
ORDER BY run_id, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting, start_y, start_x;
