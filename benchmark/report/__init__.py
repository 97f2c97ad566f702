"""A run's report: tables, statistics, findings and figures from its metrics (:mod:`~.writer`)."""
