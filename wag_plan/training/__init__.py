"""Training of the latent predictors (`wag-plan train`)."""
