"""The goal-conditioned proposal policy that seeds the planner (``wag-plan train-proposal``)."""

from wag_plan.proposal.policy import (LoadedProposal, ProposalConfig, ProposalPolicy, load_proposal,
                                      proposal_checkpoint)

__all__ = ["LoadedProposal", "ProposalConfig", "ProposalPolicy", "load_proposal", "proposal_checkpoint"]
