-- name: collision_actor_detections
-- description: How the detector saw each collision's other actor in the window_s seconds up to the collision (matches table, one protocol, whole range): frames the actor was evaluated, frames it was detected (a true positive matched to it), the last such frame, and the mean score, IoU (kitti) or centre distance (nuscenes) of those detections. Static collisions (actor -1) and actors the protocol never evaluated show 0 frames.
-- param: window_s DOUBLE = 2  seconds before the collision (the collision's own frame included)
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti')  matching protocol: nuscenes (BEV centre distance) or kitti (3D IoU)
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
), gt AS (
    SELECT episode_id, frame_idx, gt_id, tp
    FROM matches
    WHERE side = 'ground_truth' AND distance_bin = 'all' AND protocol = $protocol
      AND episode_id IN (SELECT episode_id FROM collisions)
), det AS (
    SELECT episode_id, frame_idx, gt_id, score, iou, center_dist_m
    FROM matches
    WHERE side = 'detection' AND distance_bin = 'all' AND protocol = $protocol AND tp
      AND episode_id IN (SELECT episode_id FROM collisions)
)
SELECT c.model, c.route_id, c.episode_id, c.frame_idx AS collision_frame, c.type AS collision_type, c.actor_id,
       count(g.frame_idx) AS frames_evaluated,
       count(g.frame_idx) FILTER (WHERE g.tp) AS frames_detected,
       max(g.frame_idx) FILTER (WHERE g.tp) AS last_detected_frame,
       avg(d.score) AS mean_score,
       avg(d.iou) AS mean_iou,
       avg(d.center_dist_m) AS mean_center_dist_m
FROM collisions c
LEFT JOIN gt g
  ON g.episode_id = c.episode_id AND g.gt_id = c.actor_id AND g.frame_idx BETWEEN c.first_frame AND c.frame_idx
LEFT JOIN det d ON d.episode_id = g.episode_id AND d.frame_idx = g.frame_idx AND d.gt_id = g.gt_id
GROUP BY ALL
ORDER BY c.model, c.route_id, c.episode_id, c.frame_idx, c.actor_id
