-- name: track_age
-- description: Track lifetimes per model and class (tracks table): a track's age is its age at its last frame, in seconds (frames / the episode's hz); mean, median, 90th percentile and longest, and the share of tracks younger than short_s. Class 'all' pools both classes; a track's class is its class at its last frame.
-- param: short_s DOUBLE = 1  a track whose age stays below this many seconds counts as short-lived
-- param: model VARCHAR = NULL  only this detector profile (NULL: every model)
WITH per_track AS (
    -- Grouped before the join, and the last frame found by age (it grows by one per frame of a track).
    SELECT t.model, t.episode_id, t.class, t.frames, t.age / e.hz AS age_s
    FROM (SELECT any_value(model) AS model, episode_id, track_id, arg_max(class, age) AS class,
                 count(*) AS frames, max(age) AS age
          FROM tracks
          WHERE $model IS NULL OR model = $model
          GROUP BY episode_id, track_id) t
    JOIN episodes e ON e.episode_id = t.episode_id
)
SELECT model, CASE WHEN grouping(class) = 1 THEN 'all' ELSE class END AS class,
       count(*) AS tracks,
       avg(frames) AS mean_frames,
       avg(age_s) AS mean_age_s,
       median(age_s) AS median_age_s,
       quantile_cont(age_s, 0.9) AS p90_age_s,
       max(age_s) AS max_age_s,
       avg(CAST(age_s < $short_s AS DOUBLE)) AS short_share
FROM per_track
GROUP BY GROUPING SETS ((model, class), (model))
ORDER BY model, grouping(per_track.class), per_track.class
