-- racelog's own: every step of the episodes in `chosen` (see _replay_episodes.sql), in order.
SELECT s.phase, s.agent, s.setting, s.episode, s.step, s.x, s.y, s.vx, s.vy, s.ax, s.ay,
       s.applied_ax, s.applied_ay, s.next_x, s.next_y, s.next_vx, s.next_vy, s.reward,
       s.outcome, s.action_class
FROM steps s JOIN chosen c USING (phase, agent, setting, episode)
ORDER BY s.phase, s.agent, s.setting, s.episode, s.step;
