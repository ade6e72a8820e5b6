-- name: outcomes_per_model
-- description: Driving outcomes per model from the outcome view (one outcome per episode): DS, RC and IS as the mean over routes of each route's mean over repetitions (the study's protocol), collisions summed, episodes and routes counted.
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH per_route AS (
    SELECT model, route_id,
           avg(driving_score) AS ds,
           avg(route_completion) AS rc,
           avg(infraction_penalty) AS infraction_score,
           CAST(sum(collisions) AS BIGINT) AS collisions,
           sum(route_length_m * route_completion / 100) AS driven_m,
           count(*) AS episodes,
           count(*) FILTER (WHERE source = 'leaderboard') AS from_leaderboard
    FROM outcome
    WHERE $model IS NULL OR model = $model
    GROUP BY model, route_id
)
SELECT model,
       CAST(sum(episodes) AS BIGINT) AS episodes,
       count(*) AS routes,
       avg(ds) AS "DS",
       avg(rc) AS "RC",
       avg(infraction_score) AS "IS",
       CAST(sum(collisions) AS BIGINT) AS collisions,
       sum(collisions) / nullif(sum(driven_m) / 1000, 0) AS collisions_per_km,
       CAST(sum(from_leaderboard) AS BIGINT) AS from_leaderboard
FROM per_route
GROUP BY model
ORDER BY model
