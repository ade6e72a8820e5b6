-- name: worst_routes
-- description: The n routes of lowest driving score of each model (outcome view; a route's DS is the mean over its repetitions; ties go to the route first in natural order, RouteScenario_2 before RouteScenario_10).
-- param: n INTEGER = 5  routes per model
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH per_route AS (
    SELECT model, route_id,
           count(*) AS repetitions,
           avg(driving_score) AS ds,
           avg(route_completion) AS rc,
           avg(infraction_penalty) AS infraction_score,
           CAST(sum(collisions) AS BIGINT) AS collisions,
           string_agg(DISTINCT status, '; ' ORDER BY status) AS status,
           string_agg(DISTINCT source, ', ' ORDER BY source) AS source
    FROM outcome
    WHERE $model IS NULL OR model = $model
    GROUP BY model, route_id
), ranked AS (
    SELECT *, row_number() OVER (PARTITION BY model ORDER BY ds, route_key(route_id)) AS rank
    FROM per_route
)
SELECT model, rank, route_id, repetitions, ds AS "DS", rc AS "RC", infraction_score AS "IS", collisions, status,
       source
FROM ranked
WHERE rank <= $n
ORDER BY model, rank
