-- name: metric_vs_ds
-- description: One offline metric against the driving score, per model and route (the points of a route-level correlation): both the mean over the route's repetitions; episodes without an outcome are left out.
-- param: metric VARCHAR = 'NDS'  metric name as in episode_metrics.metric (NDS, AP, ID-NDS, ATE, ADE, ...)
-- param: class VARCHAR = 'all'  object class (car, pedestrian, or 'all': the class mean)
-- param: distance_bin VARCHAR = 'all'  distance bin ('0-20m', ..., or 'all': the whole range)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
SELECT e.model, e.route_id,
       count(*) AS episodes,
       any_value(e.metric) AS metric,
       avg(e.value) AS value,
       avg(o.driving_score) AS "DS"
FROM episode_metrics e
JOIN episodes ep ON ep.episode_id = e.episode_id
JOIN outcome o ON o.model = ep.model AND o.route_id = ep.route_id AND o.repetition = ep.repetition
WHERE e.metric = $metric AND e.class = $class AND e.distance_bin = $distance_bin
  AND ($model IS NULL OR e.model = $model)
GROUP BY e.model, e.route_id
ORDER BY e.model, route_key(e.route_id)
