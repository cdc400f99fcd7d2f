-- racelog's own: the episodes of the runs in view that `racelog replay` renders, kept in a
-- temporary table `chosen` for _replay_steps.sql. Parameters may be NULL (no filter);
-- {where} is the user's extra condition (--where); `matching` counts the episodes that
-- match before the limit; `k` numbers the chosen episodes in order.
CREATE OR REPLACE TEMP TABLE chosen AS
SELECT run_id, phase, agent, setting, episode, outcome, steps, total_reward, discounted_return,
       count(*) OVER () AS matching,
       row_number() OVER (ORDER BY phase, agent, setting, episode) - 1 AS k
FROM episodes
WHERE ($phase::VARCHAR IS NULL OR phase = $phase)
  AND ($agent::VARCHAR IS NULL OR agent = $agent)
  AND ($setting::VARCHAR IS NULL OR setting = $setting)
  AND ($episodes::INTEGER[] IS NULL OR list_contains($episodes::INTEGER[], episode))
  AND {where}
ORDER BY phase, agent, setting, episode
LIMIT $limit;
