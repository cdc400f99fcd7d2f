-- Mean discounted return (gamma 0.99) and mean total reward over all episodes.
SELECT run_id, phase, agent, setting, count(*) AS n,
       avg(discounted_return) AS mean_discounted_return,
       stddev_samp(discounted_return) / sqrt(count(*)) AS stderr,
       avg(total_reward) AS mean_total_reward
FROM episodes
GROUP BY run_id, phase, agent, setting
ORDER BY run_id, phase, agent, list_position(['NS-ZV-D', 'NS-ZV-N', 'RS-ZV-D', 'RS-ZV-N', 'RS-RV-D', 'RS-RV-N'], setting), setting;  -- the paper's order
