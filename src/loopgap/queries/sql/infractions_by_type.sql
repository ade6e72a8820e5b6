-- name: infractions_by_type
-- description: Infraction events per model and type (events table, so logged episodes only; route_completed is not an infraction): count, episodes with one, count per episode and per km driven (route length x route completion of the outcome view); a type a model never had shows 0.
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH models AS (
    -- Logged episodes (events come from logs) and the distance they drove, in one pass over episodes.
    SELECT ep.model, count(*) AS episodes, sum(o.route_length_m * o.route_completion / 100) / 1000 AS km
    FROM episodes ep
    LEFT JOIN outcome o ON o.model = ep.model AND o.route_id = ep.route_id AND o.repetition = ep.repetition
    WHERE $model IS NULL OR ep.model = $model
    GROUP BY ep.model
), counts AS (
    SELECT model, type, count(*) AS n, count(DISTINCT episode_id) AS episodes_with, avg(penalty) AS mean_penalty
    FROM events
    WHERE type <> 'route_completed' AND ($model IS NULL OR model = $model)
    GROUP BY model, type
), types AS (
    SELECT * FROM (VALUES ('collision_vehicle'), ('collision_pedestrian'), ('collision_static'), ('red_light'),
                          ('stop_sign'), ('outside_route_lanes'), ('route_deviation'), ('blocked'),
                          ('timeout')) AS t(type)
    UNION
    SELECT DISTINCT type FROM counts
)
SELECT m.model, t.type,
       coalesce(c.n, 0) AS n,
       coalesce(c.episodes_with, 0) AS episodes_with,
       m.episodes,
       coalesce(c.n, 0) / m.episodes AS per_episode,
       coalesce(c.n, 0) / nullif(m.km, 0) AS per_km,
       c.mean_penalty
FROM models m
CROSS JOIN types t
LEFT JOIN counts c ON c.model = m.model AND c.type = t.type
ORDER BY m.model, t.type
