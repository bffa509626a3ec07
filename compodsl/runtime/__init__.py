"""The runtime: `compodsl run` (Chapter 3's pipeline), one module per stage.

`plan` (the spec's train/evaluate blocks at a budget, typed), `experts`
(analytic demonstrators), `collect` (expert and DAgger rollouts through an
executor), `train` (joint supervised regression through grouped
execution), `evaluate` (composed modules and baselines on seeded test
positions), `report` (report.json, report.md, metrics.csv, plots,
manifest), orchestrated with resumable stages by `run` (`run.run`).
"""
