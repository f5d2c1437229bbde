"""What the latent agents plan with: a checkpoint's encoder + predictor as a
:class:`~wag_plan.evaluation.protocol.LatentWorldModel` (``latent_model``; the proposal policy's
query too), several predictors averaged (``ensemble``) and the costs of a predicted state against
the goal (``costs``: latent and state cost; ``pose_cost``: the learned pose cost).
"""
