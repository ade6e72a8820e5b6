-- name: collision_actor_detections
-- description: How the detector saw each collision's other actor in the window_s seconds up to the collision (matches table, one protocol, whole range): frames the actor was evaluated, frames it was detected (a true positive matched to it), the last such frame, and the mean score, IoU (kitti, kitti_bev) or centre distance (nuscenes) of those detections. Static collisions (actor -1) and actors the protocol never evaluated show 0 frames.
-- param: window_s DOUBLE = 2  seconds before the collision (the collision's own frame included)
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti', 'kitti_bev')  matching protocol: nuscenes (BEV centre distance), kitti (3D IoU) or kitti_bev (KITTI's BEV IoU)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH collisions AS (
    SELECT e.episode_id, e.model, e.route_id, e.frame_idx, e.type, e.actor_id,
           min(f.frame_idx) AS first_frame
    FROM events e
    LEFT JOIN frames f
      ON f.episode_id = e.episode_id
     AND f.timestamp_ns BETWEEN e.timestamp_ns - CAST(round($window_s * 1e9) AS BIGINT) AND e.timestamp_ns
    WHERE e.type LIKE 'collision%' AND ($model IS NULL OR e.model = $model)
    GROUP BY ALL
), actor AS (
    -- One scan of matches for both sides: the actor's ground-truth rows and the true positives matched to it.
    SELECT c.episode_id, c.frame_idx AS collision_frame, c.type, m.side, m.frame_idx, m.tp, m.score, m.iou,
           m.center_dist_m
    FROM collisions c
    JOIN matches m
      ON m.episode_id = c.episode_id AND m.gt_id = c.actor_id AND m.frame_idx BETWEEN c.first_frame AND c.frame_idx
    WHERE m.distance_bin = 'all' AND m.protocol = $protocol AND (m.side = 'ground_truth' OR m.tp)
)
SELECT c.model, c.route_id, c.episode_id, c.frame_idx AS collision_frame, c.type AS collision_type, c.actor_id,
       count(*) FILTER (WHERE a.side = 'ground_truth') AS frames_evaluated,
       count(*) FILTER (WHERE a.side = 'ground_truth' AND a.tp) AS frames_detected,
       max(a.frame_idx) FILTER (WHERE a.side = 'ground_truth' AND a.tp) AS last_detected_frame,
       avg(a.score) FILTER (WHERE a.side = 'detection') AS mean_score,
       avg(a.iou) FILTER (WHERE a.side = 'detection') AS mean_iou,
       avg(a.center_dist_m) FILTER (WHERE a.side = 'detection') AS mean_center_dist_m
FROM collisions c
LEFT JOIN actor a ON a.episode_id = c.episode_id AND a.collision_frame = c.frame_idx AND a.type = c.type
-- The groups spelled out, not GROUP BY ALL: with ALL, DuckDB refuses route_key(route_id) in the ORDER BY.
GROUP BY c.model, c.route_id, c.episode_id, c.frame_idx, c.type, c.actor_id
ORDER BY c.model, route_key(c.route_id), c.episode_id, c.frame_idx, c.actor_id
