"""The agents ``wag-plan evaluate`` can run, and how a run picks one.

``baselines`` (noop, random: model-free lower bounds), ``latent`` (a planner over a latent world
model's rollouts), ``oracle`` + ``simulate`` (the true simulator as the model, privileged),
``true_dynamics`` (the latent oracle: simulator frames, the checkpoint's latent cost),
``planning`` (the ``planners`` optimisers from the settings), ``build`` (which agent a run gets).
"""
