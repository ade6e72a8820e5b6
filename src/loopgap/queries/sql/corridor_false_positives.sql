-- name: corridor_false_positives
-- description: False-positive detections (unmatched under the protocol, whole range) in the ego's corridor (box centre 0 < x_m <= ahead_m and |y_m| < half_width_m, ego frame) on frames where the ego braked hard (brake command >= min_brake while moving at >= min_speed_mps): one row per detection.
-- param: min_brake DOUBLE = 0.5  brake command in [0, 1] that counts as hard braking
-- param: min_speed_mps DOUBLE = 1  slowest ego speed that counts (holding the brake at a standstill does not)
-- param: half_width_m DOUBLE = 1.5  half-width of the corridor, metres left and right of the ego's x axis
-- param: ahead_m DOUBLE = 30  length of the corridor ahead of the ego, metres
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti', 'kitti_bev')  matching protocol: nuscenes (BEV centre distance), kitti (3D IoU) or kitti_bev (KITTI's BEV IoU)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH hard AS (
    SELECT episode_id, model, route_id, frame_idx, speed_mps, brake
    FROM frames
    WHERE brake >= $min_brake AND speed_mps >= $min_speed_mps AND ($model IS NULL OR model = $model)
), unmatched AS (
    -- matches has no box coordinates; a detection is found again by (episode, frame, class, score).
    SELECT episode_id, frame_idx, class, score
    FROM matches
    WHERE side = 'detection' AND distance_bin = 'all' AND protocol = $protocol AND NOT tp
)
SELECT h.model, h.route_id, h.episode_id, h.frame_idx, h.speed_mps, h.brake,
       d.class, d.x_m, d.y_m, d.score
FROM hard h
JOIN detections d ON d.episode_id = h.episode_id AND d.frame_idx = h.frame_idx
JOIN unmatched u
  ON u.episode_id = d.episode_id AND u.frame_idx = d.frame_idx AND u.class = d.class AND u.score = d.score
-- -w < y < w rather than abs(y) < w (the same test): DuckDB pushes a range into the scan, not abs().
WHERE d.x_m > 0 AND d.x_m <= $ahead_m AND d.y_m > -$half_width_m AND d.y_m < $half_width_m
ORDER BY h.model, route_key(h.route_id), h.episode_id, h.frame_idx, d.x_m
