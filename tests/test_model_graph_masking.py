"""KNN graph, the two relation-aware masking scores and the mask selection, against hand-computed cases."""

from __future__ import annotations

import math

import torch

from wag_plan.model.graph import (ActionToAllGraph, CompleteGraph, Graph, KnnGraph, UniformIidGraph,
                                  UniformSubsetGraph)
from wag_plan.model.masking import (BatchShard, CentralityMasker, MaskToken, RandomMasker, TemporalDynamicsMasker,
                                    centrality_scores, temporal_dynamics_scores)


def _unit(degrees: float) -> list[float]:
    return [math.cos(math.radians(degrees)), math.sin(math.radians(degrees))]


def test_knn_graph_hand_computed() -> None:
    # Nodes at 0, 20, 50 and -90 degrees: cos falls with the angle between two nodes.
    nodes = torch.tensor([[_unit(0), _unit(20), _unit(50), _unit(-90)]])
    graph = KnnGraph(2)(nodes)
    assert graph.neighbours.tolist() == [[[1, 2], [0, 2], [1, 0], [0, 1]]]
    expected = [[math.cos(math.radians(a)) for a in row] for row in ([20, 50], [20, 30], [30, 50], [90, 110])]
    torch.testing.assert_close(graph.weights[0], torch.tensor(expected))


def test_knn_ties_go_to_the_lower_index_and_self_is_excluded() -> None:
    nodes = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]])
    graph = KnnGraph(2)(nodes)
    # node 0 sees 1 and 2 at cos 1; node 3 sees everything at cos 0 -> the two lowest indices.
    assert graph.neighbours.tolist() == [[[1, 2], [0, 2], [0, 1], [0, 1]]]


def test_knn_weights_carry_gradients() -> None:
    nodes = torch.randn(3, 6, 8, requires_grad=True)
    KnnGraph(2)(nodes).adjacency().sum().backward()
    assert nodes.grad is not None and nodes.grad.abs().sum() > 0


def test_uniform_graphs_and_complete_graph() -> None:
    torch.manual_seed(0)
    nodes = torch.randn(50, 6, 8)
    subset = UniformSubsetGraph(2)(nodes).neighbours
    own = torch.arange(6)[None, :, None]
    assert (subset != own).all() and (subset[..., 0] != subset[..., 1]).all()
    iid = UniformIidGraph(2)(nodes).neighbours
    assert iid.shape == (50, 6, 2) and (iid == own).any()  # self loops happen
    complete = CompleteGraph()(nodes[:1])
    assert complete.neighbours[0, 0].tolist() == [1, 2, 3, 4, 5]
    assert complete.adjacency()[0].diagonal().abs().sum() == 0


def _graph(steps: list[list[list[int]]]) -> Graph:
    neighbours = torch.tensor([steps])  # (batch 1, time, nodes, K)
    return Graph(neighbours, torch.ones(neighbours.shape))


# Neighbour lists of 4 nodes over 3 history steps, K = 2.
STEPS = [[[1, 2], [0, 2], [1, 0], [0, 1]],
         [[3, 1], [0, 2], [1, 3], [0, 2]],
         [[3, 1], [3, 2], [0, 3], [1, 2]]]


def test_centrality_scores_hand_computed() -> None:
    # In-degrees per step: [3, 3, 2, 0], [2, 2, 2, 2], [1, 2, 2, 3] -> summed [6, 7, 6, 5].
    graph = _graph(STEPS)
    assert centrality_scores(graph.membership()).tolist() == [[6.0, 7.0, 6.0, 5.0]]
    mask = CentralityMasker(n_slots=4, budget=1, scope="instance").select(graph)
    assert mask.tolist() == [[False, True, False, False]]


def test_temporal_dynamics_scores_hand_computed() -> None:
    # Changed neighbours, step 0->1: [1, 0, 1, 1]; step 1->2: [0, 1, 1, 1] -> [1, 1, 2, 2].
    graph = _graph(STEPS)
    assert temporal_dynamics_scores(graph.membership()).tolist() == [[1.0, 1.0, 2.0, 2.0]]
    mask = TemporalDynamicsMasker(n_slots=4, budget=1, scope="instance").select(graph)
    assert mask.tolist() == [[False, False, True, False]]  # tie between 2 and 3 -> the lower index


def test_temporal_dynamics_counts_lost_neighbours_whatever_the_set_size() -> None:
    """A stable neighbour set scores 0, with or without an extra action edge or a repeated draw."""
    stable = [[[1, 2], [0, 2], [0, 1], [0, 1]]] * 3
    plain = temporal_dynamics_scores(_graph(stable).membership())
    assert plain.tolist() == [[0.0, 0.0, 0.0, 0.0]]
    with_action = torch.tensor([[[n + [3] for n in step] for step in stable]])  # every node also -> node 3
    graph = Graph(with_action, torch.ones(with_action.shape))
    assert temporal_dynamics_scores(graph.membership()).tolist() == [[0.0, 0.0, 0.0, 0.0]]
    repeated = torch.tensor([[[[1, 1], [0, 2], [0, 1], [0, 1]]] * 3])  # node 0 drew node 1 twice
    graph = Graph(repeated, torch.ones(repeated.shape))
    assert temporal_dynamics_scores(graph.membership()).tolist() == [[0.0, 0.0, 0.0, 0.0]]


def test_only_object_slots_are_masked() -> None:
    # 6 nodes; node 4 (proprio) and 5 (action) are everybody's neighbours, yet never masked.
    step = [[4, 5], [4, 5], [4, 5], [4, 5], [5, 0], [4, 1]]
    graph = _graph([step, step, step])
    assert CentralityMasker(4, 1, "instance").select(graph).tolist() == [[True, False, False, False]]


def test_batch_scope_shares_one_mask_and_sums_over_processes() -> None:
    first = _graph(STEPS)
    second = _graph([[[2, 3], [2, 3], [0, 3], [2, 0]]] * 3)  # in-degrees [2, 0, 3, 3] at every step
    both = Graph(torch.cat([first.neighbours, second.neighbours]), torch.cat([first.weights, second.weights]))
    instance = CentralityMasker(4, 1, "instance").select(both)
    assert instance.tolist() == [[False, True, False, False], [False, False, True, False]]
    batch = CentralityMasker(4, 1, "batch").select(both)  # summed [6+6, 7+0, 6+9, 5+9]
    assert batch.tolist() == [[False, False, True, False]] * 2
    # In a data-parallel run each process holds one sample; the all-reduce makes them agree.
    other_half = centrality_scores(second.membership())[:, :4]
    shard = BatchShard(all_reduce=lambda t: t.add_(other_half))
    assert CentralityMasker(4, 1, "batch").select(first, shard).tolist() == [[False, False, True, False]]


def test_random_masking_is_the_same_however_the_batch_is_sharded() -> None:
    masker = RandomMasker(4, 1, "instance")
    whole = masker.draw(6, torch.device("cpu"), BatchShard(torch.Generator().manual_seed(3), 0, 6))
    halves = [masker.draw(3, torch.device("cpu"), BatchShard(torch.Generator().manual_seed(3), offset, 6))
              for offset in (0, 3)]
    assert torch.equal(whole, torch.cat(halves))
    assert whole.sum(dim=1).tolist() == [1] * 6


def test_mask_token_leaves_the_first_frame_and_the_other_tokens() -> None:
    tokens = torch.randn(2, 3, 6, 8)
    mask_token = MaskToken(8)
    slot_mask = torch.tensor([[False, True, False, False], [True, False, False, True]])
    out = mask_token.apply_to_history(tokens, slot_mask)
    assert torch.equal(out[:, 0], tokens[:, 0])  # the first history frame is never masked
    assert torch.equal(out[:, :, 4:], tokens[:, :, 4:])  # proprio and action untouched
    assert torch.equal(out[0, 1:, 1], mask_token.token.detach().expand(2, 8))
    assert torch.equal(out[1, 1:, 3], mask_token.token.detach().expand(2, 8))
    assert torch.equal(out[0, 1:, 0], tokens[0, 1:, 0])


def test_action_to_all_keeps_the_latent_edges_and_adds_the_action_to_every_node() -> None:
    # The same 4 nodes as the hand-computed KNN case: node 3 (at -90 degrees) plays the action token,
    # which node 2's two nearest neighbours (1 and 0) leave out.
    nodes = torch.tensor([[_unit(0), _unit(20), _unit(50), _unit(-90)]])
    base, graph = KnnGraph(2)(nodes), ActionToAllGraph(KnnGraph(2))(nodes)
    assert graph.n_neighbours == 3
    torch.testing.assert_close(graph.neighbours[..., :2], base.neighbours)
    torch.testing.assert_close(graph.weights[..., :2], base.weights)
    assert graph.neighbours[..., 2].tolist() == [[3, 3, 3, 3]] and graph.weights[..., 2].tolist() == [[1.0] * 4]
    assert graph.membership()[0, 2, 3] and not base.membership()[0, 2, 3]
