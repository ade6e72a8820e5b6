-- name: missed_before_collision
-- description: Ground truth within radius_m of the ego (BEV, box centre) in the window_s seconds up to each collision that the detector missed in at least one frame: one row per collision and object, with the frames it was within the radius and the frames it was not found (not a true positive of the protocol, whole range; an object the protocol does not evaluate, beyond its class's range, counts as missed).
-- param: radius_m DOUBLE = 20  distance from the ego, metres
-- param: window_s DOUBLE = 2  seconds before the collision (the collision's own frame included)
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti', 'kitti_bev')  matching protocol: nuscenes (BEV centre distance), kitti (3D IoU) or kitti_bev (KITTI's BEV IoU)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH collisions AS (
    SELECT episode_id, model, route_id, frame_idx, timestamp_ns, type, actor_id
    FROM events
    WHERE type LIKE 'collision%' AND ($model IS NULL OR model = $model)
), near AS (
    SELECT c.model, c.route_id, c.episode_id, c.frame_idx AS collision_frame, c.type AS collision_type,
           c.actor_id AS collision_actor_id, g.id AS gt_id, g.class, g.frame_idx,
           sqrt(g.x_m * g.x_m + g.y_m * g.y_m) AS dist_m
    FROM collisions c
    JOIN ground_truth g
      ON g.episode_id = c.episode_id
     AND g.timestamp_ns BETWEEN c.timestamp_ns - CAST(round($window_s * 1e9) AS BIGINT) AND c.timestamp_ns
    -- The box test first: DuckDB pushes it into the scan (a circle it cannot), skipping most rows. It is padded by
    -- 1 um so that it never drops a box the circle keeps (x*x can round down onto r*r for x a hair above r).
    WHERE g.x_m BETWEEN -($radius_m + 1e-6) AND $radius_m + 1e-6
      AND g.y_m BETWEEN -($radius_m + 1e-6) AND $radius_m + 1e-6
      AND g.x_m * g.x_m + g.y_m * g.y_m <= $radius_m * $radius_m
), found AS (
    SELECT episode_id, frame_idx, gt_id
    FROM matches
    WHERE side = 'ground_truth' AND distance_bin = 'all' AND protocol = $protocol AND tp
      AND episode_id IN (SELECT episode_id FROM collisions)
)
SELECT n.model, n.route_id, n.episode_id, n.collision_frame, n.collision_type, n.collision_actor_id,
       n.gt_id, n.class,
       n.gt_id = n.collision_actor_id AS is_collision_actor,
       count(*) AS frames_within_radius,
       count(*) FILTER (WHERE f.gt_id IS NULL) AS frames_missed,
       min(n.dist_m) AS min_dist_m
FROM near n
LEFT JOIN found f ON f.episode_id = n.episode_id AND f.frame_idx = n.frame_idx AND f.gt_id = n.gt_id
-- The groups spelled out, not GROUP BY ALL: with ALL, DuckDB refuses route_key(route_id) in the ORDER BY.
GROUP BY n.model, n.route_id, n.episode_id, n.collision_frame, n.collision_type, n.collision_actor_id, n.gt_id,
         n.class
HAVING count(*) FILTER (WHERE f.gt_id IS NULL) > 0
ORDER BY n.model, route_key(n.route_id), n.episode_id, n.collision_frame, n.gt_id
