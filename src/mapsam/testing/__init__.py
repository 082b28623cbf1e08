"""Fixtures the tests and the benchmarks share, kept out of the stages: drawn frames with exact
labels (``shapes``), an analytic room to ray cast (``analytic_scene``) and labels degraded from GT
(``degrade``). Nothing in the pipeline imports this package."""
