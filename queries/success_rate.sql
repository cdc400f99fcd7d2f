-- Goal / crash / timeout rates per run, phase, agent and setting, with 95% Wilson intervals.
WITH counts AS (
    SELECT run_id, phase, agent, setting,
           count(*) AS n,
           count(*) FILTER (outcome = 'goal') AS goals,
           count(*) FILTER (outcome = 'crash') AS crashes,
           count(*) FILTER (outcome = 'timeout') AS timeouts
    FROM episodes
    GROUP BY ALL
), rates AS (
    SELECT *, goals / n AS goal_rate, crashes / n AS crash_rate, timeouts / n AS timeout_rate
    FROM counts
)
SELECT run_id, phase, agent, setting, n,
       round(goal_rate, 4) AS goal_rate,
       round((goal_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(goal_rate * (1 - goal_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS goal_lo,
       round((goal_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(goal_rate * (1 - goal_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS goal_hi,
       round(crash_rate, 4) AS crash_rate,
       round((crash_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(crash_rate * (1 - crash_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS crash_lo,
       round((crash_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(crash_rate * (1 - crash_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS crash_hi,
       round(timeout_rate, 4) AS timeout_rate,
       round((timeout_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(timeout_rate * (1 - timeout_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS timeout_lo,
       round((timeout_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(timeout_rate * (1 - timeout_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n), 4) AS timeout_hi
FROM rates
ORDER BY run_id, phase, agent, setting;
