-- Goal / crash / timeout rates per run, phase, agent and setting, with 95% Wilson intervals.
-- Exact values (no rounding here: tables round for display only).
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
       goal_rate,
       greatest(0.0, least(1.0, (goal_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(goal_rate * (1 - goal_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS goal_lo,
       greatest(0.0, least(1.0, (goal_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(goal_rate * (1 - goal_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS goal_hi,
       crash_rate,
       greatest(0.0, least(1.0, (crash_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(crash_rate * (1 - crash_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS crash_lo,
       greatest(0.0, least(1.0, (crash_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(crash_rate * (1 - crash_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS crash_hi,
       timeout_rate,
       greatest(0.0, least(1.0, (timeout_rate + 1.96^2 / (2 * n) - 1.96 * sqrt(timeout_rate * (1 - timeout_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS timeout_lo,
       greatest(0.0, least(1.0, (timeout_rate + 1.96^2 / (2 * n) + 1.96 * sqrt(timeout_rate * (1 - timeout_rate) / n + 1.96^2 / (4 * n^2)))
             / (1 + 1.96^2 / n))) AS timeout_hi
FROM rates
ORDER BY run_id, phase, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting;  -- the paper's order
