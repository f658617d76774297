"""The nuPlan devkit's closed-loop metrics (motional/nuplan-devkit, nuplan/planning/metrics/), written again rule by
rule as pure numpy / shapely functions over a scenario's arrays: ``trace`` (inputs and the map protocol), ``routes``
(which lanes the ego's centre and corners are in), one module per metric, and ``aggregate`` (the CLS score).
docs/nuplan-metrics.md lists each rule, its thresholds and its devkit source."""
