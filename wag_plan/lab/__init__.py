"""Research probes and experiments: the `wag-plan lab ...` commands.

What lives here answers a research question about the pipeline (does the planner
exploit the model's errors, what does the cost do over the iterations, can a linear
readout recover poses from predicted slots, ...) rather than being a pipeline stage
a user runs to train or evaluate a model.

lab sits on top of every other subpackage: it may import from data, encoders, model,
training, proposal, evaluation and reproduce, and none of them may import from lab
(only wag_plan.cli does, to register the commands). tests/test_layering.py checks it.
"""
