-- racelog's own: every step of the episodes in `chosen` (see _replay_episodes.sql), in order,
-- each with the number `k` of its episode in `chosen`; outcome and action class as codes
-- (outcome: 0 running, 1 goal, 2 crash; class: 0 none, 1 optimal, 2 secure, 3 fatal).
SELECT c.k::INTEGER AS k, s.step, s.x, s.y, s.vx, s.vy, s.ax, s.ay,
       s.applied_ax, s.applied_ay, s.next_x, s.next_y, s.next_vx, s.next_vy, s.reward,
       (CASE s.outcome WHEN 'running' THEN 0 WHEN 'goal' THEN 1 ELSE 2 END)::TINYINT
           AS outcome,
       (CASE s.action_class WHEN 'optimal' THEN 1 WHEN 'secure' THEN 2 WHEN 'fatal' THEN 3
            ELSE 0 END)::TINYINT AS action_class
FROM steps s JOIN chosen c USING (phase, agent, setting, episode)
ORDER BY c.k, s.step;
