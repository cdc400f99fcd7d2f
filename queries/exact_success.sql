-- Exact figures per run, agent and setting (the mean over the setting's start law of the
-- per-start rows of `exact`), beside the sampled goal rate of the run's evaluation
-- episodes and its 99% Wilson interval where it has them (NULL otherwise).
-- optimal/secure/fatal_share: expected decisions of each class over expected decisions;
-- goal_steps: the mean steps of the episodes that reach the goal (E[steps; goal] / p_goal,
-- NULL where the goal is never reached or the run was recorded before the column).
WITH exact_means AS (
    SELECT run_id, agent, setting,
           count(*) AS initial_states,
           sum(weight * p_goal) / sum(weight) AS p_goal,
           sum(weight * p_crash) / sum(weight) AS p_crash,
           sum(weight * p_timeout) / sum(weight) AS p_timeout,
           sum(weight * expected_steps) / sum(weight) AS expected_steps,
           sum(weight * expected_return) / sum(weight) AS expected_return,
           sum(weight * expected_optimal) / nullif(sum(weight * expected_steps), 0) AS optimal_share,
           sum(weight * expected_secure) / nullif(sum(weight * expected_steps), 0) AS secure_share,
           sum(weight * expected_fatal) / nullif(sum(weight * expected_steps), 0) AS fatal_share,
           sum(weight * expected_goal_steps) / nullif(sum(weight * p_goal), 0) AS goal_steps
    FROM exact
    GROUP BY ALL
), sampled AS (
    SELECT run_id, agent, setting, count(*) AS n,
           count(*) FILTER (outcome = 'goal') / count(*) AS goal_rate
    FROM episodes
    WHERE phase = 'eval'
    GROUP BY ALL
)
SELECT e.run_id, e.agent, e.setting, e.initial_states,
       e.p_goal, e.p_crash, e.p_timeout, e.expected_steps, e.expected_return,
       e.optimal_share, e.secure_share, e.fatal_share, e.goal_steps,
       s.n AS episodes,
       s.goal_rate AS sampled_goal_rate,
       -- CASE, not greatest/least alone: those skip NULLs (least(1.0, NULL) is 1.0)
       CASE WHEN s.n > 0 THEN greatest(0.0, least(1.0, (s.goal_rate + 2.576^2 / (2 * s.n) - 2.576 * sqrt(s.goal_rate * (1 - s.goal_rate) / s.n + 2.576^2 / (4 * s.n^2)))
             / (1 + 2.576^2 / s.n))) END AS sampled_lo99,
       CASE WHEN s.n > 0 THEN greatest(0.0, least(1.0, (s.goal_rate + 2.576^2 / (2 * s.n) + 2.576 * sqrt(s.goal_rate * (1 - s.goal_rate) / s.n + 2.576^2 / (4 * s.n^2)))
             / (1 + 2.576^2 / s.n))) END AS sampled_hi99
FROM exact_means e
LEFT JOIN sampled s USING (run_id, agent, setting)
ORDER BY e.run_id, e.agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], e.setting), e.setting;  -- the paper's order
