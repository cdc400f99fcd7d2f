-- Step by step, evaluation episode 0 of every agent in the deterministic settings: under common
-- random numbers every agent starts it in the same initial state (the paper's Figure 6).
SELECT run_id, agent, setting, episode, step, x, y, next_x, next_y, outcome
FROM steps
WHERE phase = 'eval' AND episode = 0 AND setting LIKE '%-D'
ORDER BY run_id, agent, setting, step;
