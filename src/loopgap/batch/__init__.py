"""The batch job (:mod:`loopgap.batch.job`: ingest, recompute, report, one run record) and its schedule
(:mod:`loopgap.batch.schedule`). docs/operations.md shows how to run them by hand, from cron and systemd."""
