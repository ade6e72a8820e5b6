-- name: recall_by_distance
-- description: Recall per model, class and distance bin: ground truths found over ground truths evaluated, pooled over all the model's frames (matches table, one protocol); class 'all' pools both classes, bin 'all' is the whole range.
-- param: protocol VARCHAR = 'nuscenes' IN ('nuscenes', 'kitti')  matching protocol: nuscenes (BEV centre distance) or kitti (3D IoU)
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH counts AS (
    SELECT model, class, distance_bin, grouping(class) AS pooled,
           count(*) AS ground_truths,
           count(*) FILTER (WHERE tp) AS found
    FROM matches
    WHERE side = 'ground_truth' AND protocol = $protocol AND ($model IS NULL OR model = $model)
    GROUP BY GROUPING SETS ((model, class, distance_bin), (model, distance_bin))
)
SELECT model, CASE WHEN pooled = 1 THEN 'all' ELSE class END AS class, distance_bin, ground_truths, found,
       found / ground_truths AS recall
FROM counts
ORDER BY model, pooled, counts.class,
         distance_bin = 'all', try_cast(split_part(distance_bin, '-', 1) AS DOUBLE), distance_bin
