"""Training data from the planner's own questions: ``wag-plan plan-elites`` (elites.py, cli.py).

It sits above evaluation (it plans with a checkpoint's agent) and below reproduce; the plans it
writes are executed by the data layer (`wag-plan derive --kind elites`, wag_plan/data/plans.py).
"""
