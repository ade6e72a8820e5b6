-- name: model_metrics_wide
-- description: One row per model, one column per headline metric (model_metrics): the detection metrics of the chosen class, distance bin and aggregation; ADE, FDE and the outcomes (DS, RC, IS: route means; collisions: total over routes) always over all classes and the whole range.
-- param: class VARCHAR = 'all'  object class of the detection metrics (car, pedestrian, or 'all': the class mean)
-- param: distance_bin VARCHAR = 'all'  distance bin of the detection metrics ('0-20m', ..., or 'all')
-- param: aggregation VARCHAR = 'route_mean' IN ('route_mean', 'pooled')  route_mean (mean over routes, the study's protocol) or pooled (all the model's matches at once)
WITH m AS (
    SELECT model, metric, value, n_routes
    FROM model_metrics
    WHERE (metric IN ('ADE', 'FDE', 'DS', 'RC', 'IS', 'collisions') AND class = 'all' AND distance_bin = 'all'
           AND aggregation IN ('route_mean', 'route_sum'))
       OR (metric NOT IN ('ADE', 'FDE', 'DS', 'RC', 'IS', 'collisions')
           AND class = $class AND distance_bin = $distance_bin AND aggregation = $aggregation)
)
SELECT model,
       max(value) FILTER (WHERE metric = 'AP') AS "AP",
       max(value) FILTER (WHERE metric = 'AOS') AS "AOS",
       max(value) FILTER (WHERE metric = 'ID-AP') AS "ID-AP",
       max(value) FILTER (WHERE metric = 'nuScenes-AP') AS "nuScenes-AP",
       max(value) FILTER (WHERE metric = 'NDS') AS "NDS",
       max(value) FILTER (WHERE metric = 'ID-NDS') AS "ID-NDS",
       max(value) FILTER (WHERE metric = 'ATE') AS "ATE",
       max(value) FILTER (WHERE metric = 'ASE') AS "ASE",
       max(value) FILTER (WHERE metric = 'AOE') AS "AOE",
       max(value) FILTER (WHERE metric = 'AVE') AS "AVE",
       max(value) FILTER (WHERE metric = 'ADE') AS "ADE",
       max(value) FILTER (WHERE metric = 'FDE') AS "FDE",
       max(value) FILTER (WHERE metric = 'DS') AS "DS",
       max(value) FILTER (WHERE metric = 'RC') AS "RC",
       max(value) FILTER (WHERE metric = 'IS') AS "IS",
       max(value) FILTER (WHERE metric = 'collisions') AS collisions,
       max(n_routes) AS n_routes
FROM m
GROUP BY model
ORDER BY model
