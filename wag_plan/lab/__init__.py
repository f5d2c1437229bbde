"""Research probes and experiments: the `wag-plan lab ...` commands.

What lives here answers a research question about the pipeline rather than being a
stage a user runs to train or evaluate a model:

- exploitation.py    ``check-exploitation``: does the planner beat the recorded actions only in the model?
- probe_predictor.py ``probe-predictor``: does the predictor's rollout follow the actions it is given?
  (start_history.py: a window's history as an evaluation episode's start gives it)
- cost_trace.py      ``plot-costs``: the planner's cost over its iterations, from results.json files
- pose_fit.py        ``fit-pose-readout``: the readouts of the pose cost (``evaluate --cost pose``)
- dagger.py, labels.py ``label-proposal``, ``label-fit``: DAgger labels for the proposal policy
- aggregate.py       ``aggregate``: rounds of data aggregation on a checkpoint's world model
- expert_eval.py     ``expert-eval``: the success rate of the noise-free scripted expert

lab sits on top of every other subpackage: it may import from data, encoders, model,
training, proposal, evaluation and reproduce, and none of them imports from lab (only
wag_plan.cli does, to register the commands); tests/test_layering.py checks it. What a
pipeline command also needs stays below (e.g. the teacher labels' format that
``train-proposal --labels`` reads is proposal/teacher_labels.py).
"""
