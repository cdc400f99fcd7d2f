-- racelog's own: every training metric of the runs in view, as `racelog replay --training`
-- draws them.
SELECT agent, metric, index, value FROM metrics ORDER BY agent, metric, index;
