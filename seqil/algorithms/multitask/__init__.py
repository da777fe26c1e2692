"""Multitask imitation (the survey seed; docs/design.md §4.15): one policy trained over a task
family (``joint``: behaviour cloning or DAgger over every task's demonstrations, each row
scored by its own task's mask and oracle)."""
