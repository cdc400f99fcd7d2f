-- Fractions of optimal / secure / fatal decisions (steps with an action class).
SELECT run_id, phase, agent, setting, count(*) AS n,
       round(count(*) FILTER (action_class = 'optimal') / count(*), 4) AS optimal,
       round(count(*) FILTER (action_class = 'secure') / count(*), 4) AS secure,
       round(count(*) FILTER (action_class = 'fatal') / count(*), 4) AS fatal
FROM steps
WHERE action_class IS NOT NULL
GROUP BY ALL
ORDER BY run_id, phase, agent, setting;
