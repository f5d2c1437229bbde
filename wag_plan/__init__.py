"""wag-plan: World-as-Graph world models and latent planning on PushT."""

import envs as _envs  # noqa: F401  (registers wag_plan/PushT-v0)

__version__ = "0.1.0"
