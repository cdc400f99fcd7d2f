-- Fractions of optimal / secure / fatal decisions (steps with an action class).
SELECT run_id, phase, agent, setting, count(*) AS n,
       count(*) FILTER (action_class = 'optimal') / count(*) AS optimal,
       count(*) FILTER (action_class = 'secure') / count(*) AS secure,
       count(*) FILTER (action_class = 'fatal') / count(*) AS fatal
FROM steps
WHERE action_class IS NOT NULL
GROUP BY run_id, phase, agent, setting
ORDER BY run_id, phase, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting;  -- the paper's order
