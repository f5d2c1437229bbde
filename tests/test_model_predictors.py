"""The predictors (WaG, C-JEPA, the MLP baseline): rollout shapes and semantics, shape errors, the loss
targets, every ablation switch, and checkpoints."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from wag_plan.atomic_io import save_torch_atomic
from wag_plan.model import (CJepaConfig, CJepaPredictor, MlpConfig, MlpPredictor, NormStats, WagConfig, WagPredictor,
                            WindowBatch, build_predictor, checkpoint_dict, load_predictor)
from wag_plan.model.tokens import action_index, proprio_index

DIM = 16


pytestmark = pytest.mark.usefixtures("one_torch_thread")
TINY_WAG = dict(slot_dim=DIM, mlp_width=32, proprio_head_width=16)
TINY_CJEPA = dict(slot_dim=DIM, depth=1, n_heads=2, mlp_width=32)
# history_len 3 only to share the tests' windows: the MLP reads the last frame.
TINY_MLP = dict(slot_dim=DIM, width=32, hidden_layers=2, history_len=3)


def _history(batch: int, horizon: int = 5, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, 3, 4, DIM, generator=g), torch.randn(batch, 3, 4, generator=g),
            torch.randn(batch, 2, 10, generator=g), torch.randn(batch, horizon, 10, generator=g))


def _window(batch: int = 8, seed: int = 0) -> WindowBatch:
    g = torch.Generator().manual_seed(seed)
    return WindowBatch(torch.randn(batch, 6, 4, DIM, generator=g), torch.randn(batch, 6, 4, generator=g),
                       torch.randn(batch, 5, 10, generator=g))


def _models() -> list[torch.nn.Module]:
    torch.manual_seed(0)
    return [WagPredictor(WagConfig(**TINY_WAG)).eval(),
            WagPredictor(WagConfig(**TINY_WAG, beyond_horizon="slide")).eval(),
            CJepaPredictor(CJepaConfig(**TINY_CJEPA)).eval(),
            _perturbed(MlpPredictor(MlpConfig(**TINY_MLP))).eval(),
            _perturbed(WagPredictor(WagConfig(**TINY_WAG, memory_update="residual"))).eval()]


def _perturbed(model: torch.nn.Module) -> torch.nn.Module:
    """The MLP's last layer (and the residual update's) starts at zero (it copies the last frame): give it weights, so that
    what the tests compare depends on the inputs."""
    with torch.no_grad():
        for param in model.parameters():
            param.add_(torch.randn_like(param) * 0.1)
    return model


@pytest.mark.parametrize("index", range(3), ids=["wag", "wag-slide", "cjepa"])
def test_rollout_shapes_and_the_given_action_tokens(index: int) -> None:
    model = _models()[index]
    slots, proprio, actions, candidates = _history(7, horizon=5)
    with torch.inference_mode():
        out = model.rollout(slots, proprio, actions, candidates)
        tokens = model.rollout_tokens(out)
        proprio_tokens = model.tokenizer.proprio_encoder(out.proprio)
        action_tokens = model.tokenizer.action_encoder(candidates[:, 1:])
    assert out.slots.shape == (7, 5, 4, DIM) and out.proprio.shape == (7, 5, 4)
    assert tokens.shape == (7, 5, 6, DIM)
    torch.testing.assert_close(tokens[:, :, :4], out.slots)
    torch.testing.assert_close(tokens[:, :, proprio_index(4)], proprio_tokens)
    # Predicted frame k carries candidate block k + 1 as its action token: given, never predicted.
    torch.testing.assert_close(tokens[:, :-1, action_index(4)], action_tokens)


@pytest.mark.parametrize("index", [0, 1, 3, 4], ids=["wag", "wag-slide", "mlp", "wag-residual"])
def test_later_candidate_blocks_do_not_change_earlier_frames(index: int) -> None:
    model = _models()[index]
    slots, proprio, actions, candidates = _history(4, horizon=5)
    changed = candidates.clone()
    changed[:, 3] += 5.0  # block 3 leads from predicted frame 2 to frame 3
    with torch.no_grad():
        a = model.rollout(slots, proprio, actions, candidates)
        b = model.rollout(slots, proprio, actions, changed)
    torch.testing.assert_close(a.slots[:, :3], b.slots[:, :3])
    torch.testing.assert_close(a.proprio[:, :3], b.proprio[:, :3])


def test_cjepa_causal_attention_keeps_frames_causal() -> None:
    torch.manual_seed(0)
    model = CJepaPredictor(CJepaConfig(**TINY_CJEPA, attention="causal")).eval()
    slots, proprio, actions, candidates = _history(4, horizon=3)
    changed = candidates.clone()
    changed[:, 2] += 5.0
    with torch.no_grad():
        a = model.rollout(slots, proprio, actions, candidates)
        b = model.rollout(slots, proprio, actions, changed)
    torch.testing.assert_close(a.slots[:, :2], b.slots[:, :2])
    assert not torch.allclose(a.slots[:, 2], b.slots[:, 2])


@pytest.mark.parametrize("index", range(5), ids=["wag", "wag-slide", "cjepa", "mlp", "wag-residual"])
def test_final_only_rollout_is_the_last_frame_of_the_full_one(index: int) -> None:
    model = _models()[index]
    history = _history(7, horizon=5)
    with torch.inference_mode():
        full = model.rollout(*history)
        final = model.rollout(*history, final_only=True)
    assert final.slots.shape == (7, 1, 4, DIM) and final.proprio.shape == (7, 1, 4)
    torch.testing.assert_close(final.slots, full.slots[:, -1:])
    torch.testing.assert_close(final.proprio, full.proprio[:, -1:])
    with pytest.raises(ValueError, match="every predicted frame|no token embedding"):
        model.rollout_tokens(final)


@pytest.mark.parametrize("index", range(5), ids=["wag", "wag-slide", "cjepa", "mlp", "wag-residual"])
def test_a_shared_history_equals_a_repeated_one(index: int) -> None:
    model = _models()[index]
    slots, proprio, actions, candidates = _history(1, horizon=4)
    candidates = torch.randn(6, 4, 10)
    with torch.no_grad():
        shared = model.rollout(slots, proprio, actions, candidates)
        repeated = model.rollout(slots.expand(6, -1, -1, -1), proprio.expand(6, -1, -1), actions.expand(6, -1, -1),
                                 candidates)
    torch.testing.assert_close(shared.slots, repeated.slots)
    torch.testing.assert_close(shared.proprio, repeated.proprio)


def test_rollout_is_differentiable_in_the_candidate_actions() -> None:
    model = _models()[0]
    slots, proprio, actions, candidates = _history(3, horizon=5)
    candidates.requires_grad_(True)
    out = model.rollout(slots, proprio, actions, candidates)
    (out.slots[:, -1].pow(2).mean() + out.proprio[:, -1].pow(2).mean()).backward()
    assert candidates.grad is not None and candidates.grad.abs().sum() > 0


@pytest.mark.parametrize("which, shape, message", [
    ("slots", (2, 3, 5, DIM), "slots should be 4, is 5"),
    ("slots", (2, 3, 4, DIM + 1), f"dim should be {DIM}, is {DIM + 1}"),
    ("slots", (2, 2, 4, DIM), "history should be 3, is 2"),
    ("proprio", (2, 3, 3), "proprio should be 4, is 3"),
    ("actions", (2, 3, 10), "history - 1 should be 2, is 3"),
    ("candidates", (2, 5, 8), "action should be 10, is 8"),
    ("slots", (3, 3, 4, DIM), "batch must be 1"),
])
def test_shape_errors_name_expected_and_given(which: str, shape: tuple[int, ...], message: str) -> None:
    model = _models()[0]
    inputs = dict(zip(("slots", "proprio", "actions", "candidates"), _history(2)))
    inputs[which] = torch.zeros(shape)
    with pytest.raises(ValueError, match="expected|batch must be") as err:
        model.rollout(inputs["slots"], inputs["proprio"], inputs["actions"], inputs["candidates"])
    assert message in str(err.value) and str(shape) in str(err.value)


def test_window_shape_errors() -> None:
    model = WagPredictor(WagConfig(**TINY_WAG))
    window = _window()
    with pytest.raises(ValueError, match="frames - 1 should be 5, is 4"):
        model(WindowBatch(window.slots, window.proprio, window.actions[:, :4]))


def test_the_future_loss_targets_slots_and_proprio_only() -> None:
    # Without masking the history is seen whole, so the training path and the rollout path agree;
    # the future loss is exactly the slot MSE plus the weighted proprio MSE: no action-token term.
    torch.manual_seed(0)
    cfg = WagConfig(**TINY_WAG, masking="none", proprio_loss_weight=0.5)
    model = WagPredictor(cfg).eval()
    window = _window()
    with torch.no_grad():
        parts = model(window)
        slots, proprio = model.predict_chunk(window.slots[:, :3], window.proprio[:, :3], window.actions[:, :2],
                                             window.actions[:, 2:])
    expected = ((slots - window.slots[:, 3:]) ** 2).mean() + 0.5 * ((proprio - window.proprio[:, 3:]) ** 2).mean()
    torch.testing.assert_close(parts.futu, expected)
    assert float(parts.mask.detach()) == 0.0
    assert model.encoder.n_memory == 5  # slots + proprio keep memories; the action token keeps none


def test_the_first_history_frame_reaches_the_encoder_unmasked() -> None:
    torch.manual_seed(0)
    model = WagPredictor(WagConfig(**TINY_WAG, mask_scope="instance"))
    window = _window()
    seen: list[torch.Tensor] = []
    original = model.encoder.forward
    model.encoder.forward = lambda frames, graphs, hidden: (seen.extend(frames), original(frames, graphs, hidden))[1]
    parts = model(window)
    tokens = model.tokenizer(window.slots[:, :3], window.proprio[:, :3], window.actions[:, :3])
    torch.testing.assert_close(seen[0], tokens[:, 0])
    hidden = (seen[1][:, :4] == model.mask_token.token).all(dim=-1)  # (batch, slots) masked in frame 1
    assert hidden.sum(dim=1).tolist() == [1] * 8
    assert float(parts.mask.detach()) > 0


ABLATIONS = [dict(graph=g) for g in ("knn", "uniform-iid", "uniform-subset")] + \
    [dict(graph="none", masking="random"), dict(graph="none", masking="none")] + \
    [dict(masking=m) for m in ("centrality", "temporal", "random", "none")] + \
    [dict(mask_scope=s) for s in ("batch", "instance")] + \
    [dict(tgnn=False), dict(memory_predictor=False), dict(beyond_horizon="slide"),
     dict(action_edges="all"), dict(action_edges="all", graph="none", masking="random"),
     dict(messages="edge"), dict(messages="edge", action_edges="all", masking="none"),
     dict(messages="edge", graph="none", masking="random"), dict(messages="edge", graph="uniform-iid"),
     dict(memory_update="residual"), dict(memory_update="residual", messages="edge", action_edges="all", masking="none"),
     dict(memory_update="residual", tgnn=False, memory_predictor=False),
     dict(messages="typed"), dict(messages="typed", memory_update="residual", action_edges="all", masking="none"),
     dict(tgnn=False, memory_predictor=False, graph="uniform-subset", masking="temporal", mask_scope="instance")]


@pytest.mark.parametrize("switches", ABLATIONS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()))
def test_every_ablation_switch_builds_trains_and_rolls_out(switches: dict) -> None:
    torch.manual_seed(0)
    model = WagPredictor(WagConfig(**TINY_WAG, **switches))
    parts = model(_window())
    parts.total.backward()
    assert torch.isfinite(parts.total)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
    with torch.no_grad():
        out = model.eval().rollout(*_history(3, horizon=5))
    assert out.slots.shape == (3, 5, 4, DIM) and torch.isfinite(out.slots).all()


def test_edge_messages_depend_on_the_receiver_node_messages_do_not() -> None:
    """What sets EdgeMlpGnn apart: what a node hears from the same neighbour changes with the
    receiver's own features (how it stands relative to the sender); TemporalGnn's message is a
    map of the neighbours alone."""
    from wag_plan.model.graph import Graph
    from wag_plan.model.tgnn import EdgeMlpGnn, TemporalGnn

    torch.manual_seed(0)
    graph = Graph(torch.tensor([[[1], [0]]]), torch.ones(1, 2, 1))  # node 0 hears node 1 and vice versa
    sender, receivers = torch.randn(DIM), torch.randn(2, DIM)

    def heard(layer: EdgeMlpGnn | TemporalGnn, receiver: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return layer.messages(torch.stack([receiver, sender])[None], graph, 1)

    edge, node = EdgeMlpGnn(DIM, 32), TemporalGnn(DIM, 32)
    assert (heard(edge, receivers[0]) - heard(edge, receivers[1])).abs().max() > 1e-3
    torch.testing.assert_close(heard(node, receivers[0]), heard(node, receivers[1]))


def test_edge_messages_sum_over_the_listed_neighbours_with_their_weights() -> None:
    """The gathered edges agree with a dense sum over every (receiver, node) pair weighted by the
    adjacency, duplicates in a neighbour list counted as often as they are listed."""
    from wag_plan.model.graph import Graph
    from wag_plan.model.tgnn import EdgeMlpGnn

    torch.manual_seed(0)
    layer = EdgeMlpGnn(DIM, 32)
    nodes = torch.randn(3, 6, DIM)
    neighbours = torch.tensor([[0, 2, 2], [3, 4, 5], [1, 1, 1], [5, 0, 2], [2, 3, 4], [0, 1, 2]]).expand(3, -1, -1)
    graph = Graph(neighbours, torch.rand(3, 6, 3))
    with torch.no_grad():
        normed = layer.norm(nodes)
        pairs = torch.relu(layer.receiver_weight(normed[:, :5, None]) + layer.sender_weight(normed)[:, None])
        dense = layer.message_weight((graph.adjacency()[:, :5, :, None] * pairs).sum(2) / 3)
        torch.testing.assert_close(layer.messages(nodes, graph, 5), dense)


def test_edge_messages_are_checked_and_saved_in_the_config(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="messages must be one of"):
        WagConfig(messages="pairs")
    with pytest.raises(ValueError, match="--no-tgnn"):
        WagConfig(messages="edge", tgnn=False)
    cfg = WagConfig(**TINY_WAG, messages="edge")
    torch.manual_seed(0)
    path = tmp_path / "edge.pt"
    save_torch_atomic(path, checkpoint_dict(build_predictor(cfg).eval(), STATS, "somehash", epoch=1, val_loss=0.5))
    assert load_predictor(path).predictor.config.messages == "edge"
    with pytest.raises(ValueError, match="different config"):
        load_predictor(path, requested=WagConfig(**TINY_WAG))


def test_a_gru_memory_cannot_grow_past_its_range_the_residual_update_can() -> None:
    """Why the residual update exists: a GRU's next state mixes its memory with a tanh candidate, so
    no input moves an entry beyond max(|h|, 1); the residual update starts as a copy of its anchor
    and learns a shift of such an entry (3 -> 3.5) in a few hundred steps."""
    from wag_plan.model.tgnn import NodeGru, ResidualNodeUpdate

    torch.manual_seed(0)
    memory = torch.full((64, 5, DIM), 3.0)
    inputs = torch.randn(64, 5, 32) * 10
    with torch.no_grad():  # illustrates the bound (a convex mix of 3 and tanh), which cannot fail
        assert NodeGru(32, DIM)(inputs, memory).abs().max() <= 3.0
    update = ResidualNodeUpdate(32, DIM, 32)
    with torch.no_grad():
        torch.testing.assert_close(update(inputs, memory), memory)  # untrained: a copy
        torch.testing.assert_close(update(inputs, memory, memory + 1), memory + 1)  # of its anchor
    optimizer = torch.optim.Adam(update.parameters(), lr=1e-2)
    for _ in range(300):
        optimizer.zero_grad()
        loss = (update(inputs, memory) - 3.5).square().mean()
        loss.backward()
        optimizer.step()
    assert float(loss.detach()) < 1e-3


def test_a_checkpoint_that_named_its_grus_loads(tmp_path: Path) -> None:
    """Checkpoints from before --memory-update stored the GRUs as encoder.memory_gru and
    future_predictor.predictor_gru; they load into the renamed modules unchanged."""
    torch.manual_seed(0)
    model = build_predictor(WagConfig(**TINY_WAG)).eval()
    saved = checkpoint_dict(model, STATS, "somehash", epoch=1, val_loss=0.5)
    renamed = {}
    for key, value in saved["state_dict"].items():
        key = key.replace("encoder.memory_update.", "encoder.memory_gru.")
        renamed[key.replace("future_predictor.predictor_update.", "future_predictor.predictor_gru.")] = value
    assert any(".memory_gru." in key for key in renamed) and any(".predictor_gru." in key for key in renamed)
    del saved["config"]["memory_update"]
    saved["state_dict"] = renamed
    path = tmp_path / "old.pt"
    save_torch_atomic(path, saved)
    history = _history(2, horizon=4)
    with torch.no_grad():
        torch.testing.assert_close(load_predictor(path).predictor.rollout(*history).slots, model.rollout(*history).slots)


def test_graph_none_refuses_graph_scored_masking() -> None:
    with pytest.raises(ValueError, match="graph='none'"):
        WagConfig(graph="none", masking="centrality")


def test_cjepa_trains_one_step() -> None:
    torch.manual_seed(0)
    model = CJepaPredictor(CJepaConfig(**TINY_CJEPA))
    parts = model(_window())
    parts.total.backward()
    assert float(parts.mask.detach()) > 0 and float(parts.futu.detach()) > 0


STATS = NormStats((0.0,) * 10, (1.0,) * 10, (0.0,) * 4, (1.0,) * 4, slot_mean=(0.5,) * (4 * DIM), slot_std=0.1)


@pytest.mark.parametrize("cfg", [WagConfig(**TINY_WAG), CJepaConfig(**TINY_CJEPA), MlpConfig(**TINY_MLP)],
                         ids=["wag", "cjepa", "mlp"])
def test_checkpoint_round_trip_and_config_refusal(tmp_path: Path, cfg) -> None:
    torch.manual_seed(0)
    model = build_predictor(cfg).eval()
    path = tmp_path / "best.pt"
    save_torch_atomic(path, checkpoint_dict(model, STATS, "somehash", epoch=3, val_loss=0.5))
    loaded = load_predictor(path, requested=cfg)
    assert loaded.encoder_hash == "somehash" and loaded.epoch == 3 and loaded.stats == STATS
    assert not loaded.predictor.training
    history = _history(2, horizon=4)
    with torch.no_grad():
        torch.testing.assert_close(loaded.predictor.rollout(*history).slots, model.rollout(*history).slots)
    if isinstance(cfg, WagConfig):
        sliding = load_predictor(path, beyond_horizon="slide").predictor
        assert sliding.config.beyond_horizon == "slide" and sliding.max_chunk == 3
    other = {WagConfig: WagConfig(**{**TINY_WAG, "mlp_width": 64}),
             CJepaConfig: CJepaConfig(**{**TINY_CJEPA, "depth": 2}),
             MlpConfig: MlpConfig(**{**TINY_MLP, "width": 64})}[type(cfg)]
    with pytest.raises(ValueError, match="different config") as err:
        load_predictor(path, requested=other)
    assert "saved:" in str(err.value) and "requested:" in str(err.value)


def test_a_checkpoint_that_predates_a_config_field_loads_against_the_default(tmp_path: Path) -> None:
    """A field added after a checkpoint was saved takes its default when loading; the config check
    compares the config as loaded, so it must accept the same file (it refused it before)."""
    cfg = WagConfig(**TINY_WAG)
    model = build_predictor(cfg).eval()
    saved = checkpoint_dict(model, STATS, "somehash", epoch=1, val_loss=0.5)
    assert cfg.action_edges == WagConfig.action_edges  # the default, so dropping the field loses nothing
    assert cfg.messages == WagConfig.messages
    del saved["config"]["action_edges"], saved["config"]["messages"]
    path = tmp_path / "old.pt"
    save_torch_atomic(path, saved)
    assert load_predictor(path, requested=cfg).predictor.config == cfg
    with pytest.raises(ValueError, match="different config"):
        load_predictor(path, requested=WagConfig(**{**TINY_WAG, "action_edges": "all" if cfg.action_edges != "all"
                                                     else "graph"}))


def test_typed_messages_weigh_each_sender_with_its_own_matrix() -> None:
    """TypedGnn against a dense sum: node i hears sum_j A_ij W_j LN(x_j) / K, and its own token through
    its own W_self,i; swapping a receiver's two senders changes what it hears (TemporalGnn's
    shared W_nbr does not notice with equal edge weights)."""
    from wag_plan.model.graph import Graph
    from wag_plan.model.tgnn import TemporalGnn, TypedGnn

    torch.manual_seed(0)
    layer = TypedGnn(DIM, 32, 6)
    nodes = torch.randn(2, 6, DIM)
    neighbours = torch.tensor([[1, 2], [0, 3], [3, 5], [2, 4], [0, 5], [1, 2]]).expand(2, -1, -1)
    graph = Graph(neighbours, torch.ones(2, 6, 2))
    with torch.no_grad():
        normed = layer.norm(nodes)
        dense = sum(graph.adjacency()[:, :5, j, None] * (normed[:, j] @ layer.sender_weights[j])[:, None]
                    for j in range(6)) / 2
        torch.testing.assert_close(layer.messages(nodes, graph, 5), dense)
        own = torch.stack([normed[:, i] @ layer.self_weights[i] + layer.self_bias[i] for i in range(5)], dim=1)
        torch.testing.assert_close(layer(nodes, graph, 5), torch.nn.functional.gelu(own + dense))
        swapped = nodes[:, [0, 2, 1, 3, 4, 5]]  # node 0's senders 1 and 2 trade tokens
        assert not torch.allclose(layer.messages(swapped, graph, 1), layer.messages(nodes, graph, 1))
        shared = TemporalGnn(DIM, 32)
        torch.testing.assert_close(shared.messages(swapped, graph, 1), shared.messages(nodes, graph, 1))


def test_a_masked_slot_is_anchored_at_its_memory_under_the_residual_update() -> None:
    """Inside the history the residual update adds its change to the observed token; a masked
    slot's token is the mask token, so its anchor is its own memory (an untrained update, whose
    change is zero, then keeps the memory for it and takes the observation for the others)."""
    from wag_plan.model.graph import Graph
    from wag_plan.model.tgnn import ResidualNodeUpdate, TemporalGnn, TransitionEncoder

    torch.manual_seed(0)
    encoder = TransitionEncoder(TemporalGnn(DIM, 32), ResidualNodeUpdate(32, DIM, 32), n_memory=5)
    memory, frame = torch.randn(2, 5, DIM), torch.randn(2, 6, DIM)
    graph = Graph(torch.tensor([[1, 2], [0, 2], [0, 1], [4, 5], [3, 5], [3, 4]]).expand(2, -1, -1), torch.ones(2, 6, 2))
    hidden = torch.tensor([[True, False, False, False], [False, False, True, False]])
    with torch.no_grad():
        out = encoder.step(memory, frame, graph, hidden)
        torch.testing.assert_close(out[0, 0], memory[0, 0])
        torch.testing.assert_close(out[1, 2], memory[1, 2])
        torch.testing.assert_close(out[0, 1:], frame[0, 1:5])
        torch.testing.assert_close(encoder.step(memory, frame, graph), frame[:, :5])
