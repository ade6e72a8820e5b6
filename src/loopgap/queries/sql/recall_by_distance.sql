-- name: recall_by_distance
-- description: Recall per model, class and distance bin: ground truths found over ground truths evaluated, pooled over all the model's frames (matches table, one protocol); class 'all' pools both classes, bin 'all' is the whole range.
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti', 'kitti_bev')  matching protocol: nuscenes (BEV centre distance), kitti (3D IoU) or kitti_bev (KITTI's BEV IoU)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH per_class AS (
    SELECT model, class, distance_bin, count(*) AS ground_truths, count_if(tp) AS found
    FROM matches
    WHERE side = 'ground_truth' AND protocol = $protocol AND ($model IS NULL OR model = $model)
    GROUP BY model, class, distance_bin
), counts AS (
    -- The pooled class from the per-class counts: one pass over matches, not two.
    SELECT *, 0 AS pooled FROM per_class
    UNION ALL
    SELECT model, 'all', distance_bin, sum(ground_truths), sum(found), 1 FROM per_class GROUP BY model, distance_bin
)
SELECT model, class, distance_bin, CAST(ground_truths AS BIGINT) AS ground_truths, CAST(found AS BIGINT) AS found,
       found / ground_truths AS recall
FROM counts
ORDER BY model, pooled, class,
         distance_bin = 'all', try_cast(split_part(distance_bin, '-', 1) AS DOUBLE), distance_bin
