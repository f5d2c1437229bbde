"""Slot encoder: shapes, determinism, decoding, a tiny training run, and the slot cache."""

import json

import numpy as np
import pytest
import torch

from wag_plan.cli import main
from wag_plan.encoders import (SlotAutoencoder, SlotEncoderConfig, StaleSlotCacheError, StateEncoder,
                               encode_dataset, load_encoder, load_slot_cache)
from wag_plan.encoders.frames import write_random_frames
from wag_plan.encoders.losses import LossConfig, supervised_loss
from wag_plan.encoders.slot_attention import pixels_to_tensor, weights_megabytes
from wag_plan.encoders.training import TrainConfig, train_slot_encoder


pytestmark = pytest.mark.usefixtures("one_torch_thread")


SMALL = SlotEncoderConfig(cnn_channels=16, feat_dim=32, decoder_hidden=32)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    write_random_frames(d, n_train=300, n_val=64, seed=0)
    return d


def test_shapes_determinism_decode(data):
    torch.manual_seed(0)
    model = SlotAutoencoder()
    assert weights_megabytes(model) < 10
    px = np.load(data / "val" / "pixels.npy")[:6]
    a = model.encode(pixels=px)
    assert a.shape == (6, 4, 128) and a.dtype == torch.float32
    assert torch.equal(a, model.encode(pixels=px))                 # no sampling noise
    assert torch.allclose(a[2:4], model.encode(pixels=px[2:4]), atol=1e-5)  # no batch coupling
    recon, masks = model.decode(a)
    assert recon.shape == (6, 3, 64, 64) and masks.shape == (6, 4, 64, 64)
    assert torch.allclose(masks.sum(1), torch.ones(6, 64, 64), atol=1e-5)
    with pytest.raises(ValueError):
        model.encode(state=np.zeros((1, 7), np.float32))


def test_tiny_training_lowers_loss(data, tmp_path):
    torch.manual_seed(0)
    model = SlotAutoencoder(SMALL)
    px = np.load(data / "train" / "pixels.npy")[:16]
    st = np.load(data / "train" / "state.npy")[:16]
    from envs import PushTRenderer
    r = PushTRenderer(64)
    masks = torch.as_tensor(np.stack([r.mask(s) for s in st]))
    x = pixels_to_tensor(px)
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    cfg = LossConfig()
    losses = []
    cells = torch.arange(0, 1024, 4)  # a quarter of the decoder cells, as in training
    for _ in range(25):
        loss = supervised_loss(model(x, cells), x, masks, cfg, 2, cells)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3])


def test_train_resume_report_encode_cli(data, tmp_path):
    out = tmp_path / "enc.pt"
    cfg = TrainConfig(batch_size=8, val_every=5, val_frames=32, warmup_steps=2)
    small = SMALL
    info = train_slot_encoder(data, out, steps=5, cfg=cfg, model_cfg=small, device="cpu", progress=False)
    assert info["total_steps"] == 5 and -1 <= info["val"]["fg_ari"] <= 1
    info = train_slot_encoder(data, out, steps=8, cfg=cfg, model_cfg=small, device="cpu", progress=False,
                              resume=True)
    assert info["total_steps"] == 8
    assert out.stat().st_size < 10 * 2 ** 20
    enc = load_encoder(out)
    assert isinstance(enc, SlotAutoencoder)
    js = tmp_path / "r.json"
    assert main(["encoder-report", "--checkpoint", str(out), "--data", str(data), "--frames", "16",
                 "--png", str(tmp_path / "r.png"), "--json", str(js)]) == 0
    rep = json.loads(js.read_text())
    assert {"fg_ari", "slot_order_consistency", "iou_agent", "iou_block"} <= set(rep)
    assert (tmp_path / "r.png").stat().st_size > 0
    assert main(["encode", "--data", str(data), "--checkpoint", str(out), "--batch-size", "100",
                 "--device", "cpu"]) == 0
    cache = load_slot_cache(data, enc.encoder_hash())
    assert cache["train"].shape == (300, 4, 128) and cache["train"].dtype == np.float16
    px = np.load(data / "val" / "pixels.npy")[:4]
    assert np.allclose(cache["val"][:4], enc.encode(pixels=px).numpy(), atol=2e-2)


def test_stale_cache_refused(data, tmp_path):
    state_enc = StateEncoder()
    root = encode_dataset(data, state_enc, batch_size=128, progress=False)
    meta = json.loads((root / "meta.json").read_text())
    assert meta["encoder_hash"] == state_enc.encoder_hash() and meta["dtype"] == "float16"
    cache = load_slot_cache(data, state_enc.encoder_hash())
    st = np.load(data / "val" / "state.npy")[:3]
    assert np.allclose(cache["val"][:3], state_enc.encode(state=st).numpy(), atol=2e-2)
    other = StateEncoder.from_checkpoint({**state_enc.checkpoint(), "config": {"embedding_seed": 1}})
    other = StateEncoder(other.config)
    assert other.encoder_hash() != state_enc.encoder_hash()
    with pytest.raises(StaleSlotCacheError, match="no complete slot cache"):
        load_slot_cache(data, other.encoder_hash())
    # A cache folder whose meta names another encoder (e.g. copied by hand) is refused too.
    fake = root.parent / other.encoder_hash()
    fake.mkdir()
    (fake / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(StaleSlotCacheError, match="stale"):
        load_slot_cache(data, other.encoder_hash())


def test_minutes_is_the_runs_total_so_a_resume_does_not_restart_the_budget(data, tmp_path):
    out = tmp_path / "enc.pt"
    cfg = TrainConfig(batch_size=8, val_every=3, val_frames=32, warmup_steps=2)
    train_slot_encoder(data, out, steps=6, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False)
    trained_min = torch.load(tmp_path / "enc.pt.state.pt", weights_only=True)["trained_s"] / 60
    # The state already trained longer than this total budget: the resume adds no step.
    info = train_slot_encoder(data, out, steps=100, minutes=0.5 * trained_min, cfg=cfg, model_cfg=SMALL,
                              device="cpu", progress=False, resume=True)
    assert info["total_steps"] == 6
    info = train_slot_encoder(data, out, steps=9, minutes=100 * trained_min + 1, cfg=cfg, model_cfg=SMALL,
                              device="cpu", progress=False, resume=True)
    assert info["total_steps"] == 9


def test_keep_last_writes_the_latest_weights_even_with_nothing_left_to_train(data, tmp_path):
    out = tmp_path / "enc.pt"
    cfg = TrainConfig(batch_size=8, val_every=3, val_frames=32, warmup_steps=2)
    best = train_slot_encoder(data, out, steps=9, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False)
    state = torch.load(tmp_path / "enc.pt.state.pt", weights_only=True)
    scores = [e["score"] for e in state["history"]]
    assert best["step"] == state["history"][int(np.argmax(scores))]["step"] < 9  # so "last" differs
    # Resumed with a zero budget, --keep last replaces the best weights by the latest ones (step 9).
    info = train_slot_encoder(data, out, minutes=0, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False,
                              resume=True, keep="last")
    last = torch.load(out, weights_only=True)
    assert info["step"] == 9 and info["total_steps"] == 9
    assert last["info"]["step"] == 9
    for name, tensor in state["state_dict"].items():
        assert torch.equal(last["state_dict"][name], tensor), name
    with pytest.raises(ValueError, match="keep"):
        train_slot_encoder(data, out, steps=1, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False, keep="first")


def test_resume_keeps_weights_saved_after_the_state_when_they_score_better(data, tmp_path):
    """A run stopped between writing ``out`` and its state leaves ``out`` one validation ahead:
    the resumed run must not replace it with weights that only beat the state's older best."""
    out = tmp_path / "enc.pt"
    cfg = TrainConfig(batch_size=8, val_every=2, val_frames=32, warmup_steps=2)
    train_slot_encoder(data, out, steps=4, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False)
    ahead = torch.load(out, weights_only=True)
    ahead["info"] = dict(ahead["info"], step=5, val=dict(ahead["info"]["val"], score=2.0))  # no real score reaches 2
    torch.save(ahead, out)
    train_slot_encoder(data, out, steps=10, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False, resume=True)
    assert torch.load(out, weights_only=True)["info"]["step"] == 5
    assert torch.load(tmp_path / "enc.pt.state.pt", weights_only=True)["best_score"] == 2.0
    # Weights older than the state (the usual case) do not override the state's own best.
    train_slot_encoder(data, tmp_path / "b.pt", steps=4, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False)
    behind = torch.load(tmp_path / "b.pt", weights_only=True)
    behind["info"] = dict(behind["info"], step=2, val=dict(behind["info"]["val"], score=2.0))
    torch.save(behind, tmp_path / "b.pt")
    train_slot_encoder(data, tmp_path / "b.pt", steps=6, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False,
                       resume=True)
    assert torch.load(tmp_path / "b.pt.state.pt", weights_only=True)["best_score"] < 2.0


def test_metrics_read_the_decoders_masks_and_attention_ones_are_prefixed(data):
    """The targets are judged on what the slots alone draw (the decoder); the attention masks keep
    their own, prefixed, metrics."""
    from wag_plan.encoders.frames import FrameSplit
    from wag_plan.encoders.metrics import decomposition_metrics
    from wag_plan.encoders.training import evaluate, predict_masks
    torch.manual_seed(0)
    model = SlotAutoencoder(SMALL)
    pixels, _, masks = FrameSplit(data, "val").batch(np.arange(16))
    attn, dec, _ = predict_masks(model, pixels)
    m = evaluate(model, pixels, masks)
    from_decoder = decomposition_metrics(masks, dec)
    from_attention = decomposition_metrics(masks, attn)
    assert from_decoder["fg_ari"] != from_attention["fg_ari"]  # else this test could not tell them apart
    assert m["fg_ari"] == pytest.approx(from_decoder["fg_ari"])
    assert m["attn_fg_ari"] == pytest.approx(from_attention["fg_ari"])
    assert m["iou_block"] == pytest.approx(from_decoder["iou_block"])


def test_resume_continues_exactly_and_refuses_other_settings(data, tmp_path):
    cfg = TrainConfig(batch_size=8, val_every=4, val_frames=32, warmup_steps=2)
    straight, split = tmp_path / "straight.pt", tmp_path / "split.pt"
    train_slot_encoder(data, straight, steps=8, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False, keep="last")
    train_slot_encoder(data, split, steps=4, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False, keep="last")
    train_slot_encoder(data, split, steps=8, cfg=cfg, model_cfg=SMALL, device="cpu", progress=False, keep="last",
                       resume=True)
    a, b = (torch.load(p, weights_only=True)["state_dict"] for p in (straight, split))
    assert all(torch.equal(a[k], b[k]) for k in a)  # the batches and decoder cells continued, not restarted
    with pytest.raises(ValueError, match="different config"):
        train_slot_encoder(data, split, steps=12, cfg=TrainConfig(batch_size=16, val_every=4, val_frames=32,
                                                                  warmup_steps=2),
                           model_cfg=SMALL, device="cpu", progress=False, resume=True)


def test_encode_remakes_a_cache_of_an_older_version_of_the_dataset(data, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(data, copy)
    enc = StateEncoder()
    root = encode_dataset(copy, enc, batch_size=128, progress=False)
    old_fp = json.loads((root / "meta.json").read_text())["dataset_fingerprint"]
    meta = json.loads((copy / "meta.json").read_text())
    (copy / "meta.json").write_text(json.dumps({**meta, "recollected": True}))  # same sizes, new version
    with pytest.raises(StaleSlotCacheError, match="another version of the dataset"):
        load_slot_cache(copy, enc.encoder_hash())
    root = encode_dataset(copy, enc, batch_size=128, progress=False)  # remade, not refused forever
    assert json.loads((root / "meta.json").read_text())["dataset_fingerprint"] != old_fp
    assert load_slot_cache(copy, enc.encoder_hash())["train"].shape == (300, 4, 128)
    # An interrupted encode of the older version: its finished split is not reused under the new one.
    (root / "meta.json").unlink()
    (root / "encoding.json").write_text(json.dumps({"dataset_fingerprint": old_fp}))
    stale = np.lib.format.open_memmap(root / "train" / "slots.npy", mode="r+")
    stale[:] = 7.0
    del stale
    encode_dataset(copy, enc, batch_size=128, progress=False)
    assert float(np.abs(load_slot_cache(copy, enc.encoder_hash())["train"]).max()) < 7.0
    assert not (root / "encoding.json").exists()
