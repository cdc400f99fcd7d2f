-- racelog's own: the initial state of every evaluation episode of `optimal`, per setting, for
-- the report's ceiling (the exact goal probability over the same starts).
SELECT setting, start_x, start_y, start_vx, start_vy FROM episodes
WHERE phase = 'eval' AND agent = 'optimal'
ORDER BY setting, episode;
