-- Exact goal probability from each start cell at zero velocity, per run, agent and setting
-- (the per-cell map of deep statistical model checking, without its sampling error).
SELECT run_id, agent, setting, start_x, start_y, p_goal, p_crash, p_timeout, expected_steps
FROM exact
WHERE start_vx = 0 AND start_vy = 0
ORDER BY run_id, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting, start_y, start_x;
