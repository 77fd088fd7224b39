"""Training: config, pairing, the loop, checkpoints, resume, validation Acc15, bad input."""

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")
pytest.importorskip("safetensors")
pytest.importorskip("tqdm")

import bankgen  # noqa: E402
import trainbanks  # noqa: E402

from matcher.data.template_table import TemplateTable  # noqa: E402
from matcher.nets import checkpoint as ckpt  # noqa: E402
from matcher.training.cli import main  # noqa: E402
from matcher.training.config import ConfigError, resolve  # noqa: E402
from matcher.training.pairs import pair_queries  # noqa: E402
from template_bank import Bank, save_bank  # noqa: E402

torch.set_num_threads(2)
ROOT = Path(__file__).resolve().parents[1]
FAST = ["input_size=32", "batch_size=16", "warmup_iters=2", "progress=false", "log_every=1"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    t = trainbanks.write(d / "t.h5", (1, 2), 32, level=1)
    q = trainbanks.write(d / "q.h5", (1, 2), 32, level=1, queries=True, seed=3)
    return d, str(t), str(q)


def read_metrics(out):
    return [json.loads(x) for x in (Path(out) / "metrics.jsonl").read_text().splitlines()]


# ------------------------------------------------------------------ config
def test_config_defaults_overrides_and_unknown(tmp_path):
    cfg = resolve(None, ["lr=1e-3", "model=resnet18", "grid=[7,7]", "augment=true"])
    assert cfg["lr"] == 1e-3 and cfg["model"] == "resnet18" and cfg["grid"] == [7, 7]
    assert cfg["augment"] is True and cfg["tau"] == 0.1 and cfg["weight_decay"] == 5e-4
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"epochs": 3, "tau": 0.2}))
    cfg = resolve(str(f), ["tau=0.05"])
    assert cfg["epochs"] == 3 and cfg["tau"] == 0.05
    with pytest.raises(ConfigError, match="unknown config key.*'lrr'"):
        resolve(None, ["lrr=1"])
    f.write_text(json.dumps({"bogus": 1}))
    with pytest.raises(ConfigError, match="bogus"):
        resolve(str(f))
    with pytest.raises(ConfigError, match="key=value"):
        resolve(None, ["lr"])


def test_help_documents_options(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for word in ("--templates", "--queries", "--resume", "torchrun", "warmup_iters",
                 "exclude_positive", "max_positive_deg"):
        assert word in text


# ------------------------------------------------------------------ pairing
def test_pairing_counts_queries_without_positive(tmp_path):
    t = save_bank(tmp_path / "t.h5", "templates", bankgen.objects((1, 2)),
                  bankgen.template_rows((1, 2), 5, 32), config={}, producer="t")
    q = save_bank(tmp_path / "q.h5", "queries", bankgen.objects((1, 2)),
                  bankgen.query_rows((1, 2), 10, 32), config={}, producer="t")
    index = TemplateTable.build([Bank(t)])
    qb = Bank(q)
    kept, pos, counts = pair_queries(qb, index, np.arange(len(qb)), 5.0)
    assert counts == {"queries": 20, "no_object": 0, "no_positive": 10, "pairs": 10}
    assert (index.obj[pos] == qb.read("obj_id")[kept]).all()
    ang = np.degrees(np.arccos(np.clip((index.view_dir[pos] * qb.read("view_dir")[kept]).sum(1),
                                       -1, 1)))
    assert ang.max() < 1e-3


def test_pairing_inplane(tmp_path):
    rows = bankgen.template_rows((1,), 3, 32, inplane_steps=4)
    t = save_bank(tmp_path / "t.h5", "templates", bankgen.objects((1,)), rows, config={},
                  producer="t")
    index = TemplateTable.build([Bank(t)])
    qrows = bankgen.query_rows((1,), 3, 32)
    qrows["inplane_deg"] = np.zeros(3, np.float32)
    q = save_bank(tmp_path / "q.h5", "queries", bankgen.objects((1,)), qrows, config={},
                  producer="t", optional_fields=("inplane_deg",))
    _, pos, _ = pair_queries(Bank(q), index, np.arange(3), 5.0)
    assert (index.inplane_deg[pos] == 0).all()


# ------------------------------------------------------------------ bad input
def test_no_positive_anywhere_is_an_error(tmp_path, capsys):
    t = save_bank(tmp_path / "t.h5", "templates", bankgen.objects((1,)),
                  bankgen.subset(bankgen.template_rows((1,), 6, 32), slice(0, 3)), config={},
                  producer="t")
    q = save_bank(tmp_path / "q.h5", "queries", bankgen.objects((1,)),
                  bankgen.subset(bankgen.query_rows((1,), 6, 32), slice(3, 6)), config={},
                  producer="t")
    assert main(["--templates", str(t), "--queries", str(q), "--out", str(tmp_path / "o"),
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert "no usable training pairs" in err
    assert "3 without a template within 5.0 deg" in err


def test_no_matching_objects(tmp_path, tiny, capsys):
    _, t, q = tiny
    assert main(["--templates", t, "--queries", q, "--out", str(tmp_path / "o"),
                 "--dataset", "lm", "--split", "split1", *FAST]) == 2
    assert "no training objects" in capsys.readouterr().err


def test_size_mismatch_refused_unless_resize(tmp_path, tiny, capsys):
    _, t, q = tiny
    args = ["--templates", t, "--queries", q, "--out", str(tmp_path / "o"), *FAST,
            "input_size=40", "max_steps=1", "epochs=1"]
    assert main(args) == 2
    assert "32x32 but the model takes 40x40" in capsys.readouterr().err
    assert main(args + ["resize=true"]) == 0


def test_unknown_key_and_bad_model_exit_2(tmp_path, tiny, capsys):
    _, t, q = tiny
    base = ["--templates", t, "--queries", q, "--out", str(tmp_path / "o")]
    assert main(base + ["nope=1"]) == 2
    assert "unknown config key" in capsys.readouterr().err
    assert main(base + ["model=vgg"]) == 2
    assert main(base + ["loss=triplet"]) == 2
    assert "global" in capsys.readouterr().err


def test_nan_loss_stops_and_keeps_last_checkpoint(tmp_path, tiny, capsys):
    _, t, q = tiny
    out = tmp_path / "o"
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST]
    assert main(args + ["epochs=1"]) == 0
    before = (out / "model.safetensors").read_bytes()
    assert main(args + ["epochs=3", "--resume", "lr=1e30", "warmup_iters=0"]) == 1  # failed run
    assert "loss is" in capsys.readouterr().err
    assert (out / "model.safetensors").read_bytes() == before


# ------------------------------------------------------------------ loop, checkpoints
def test_train_writes_checkpoint_and_metrics(tmp_path, tiny):
    _, t, q = tiny
    out = tmp_path / "run"
    assert main(["--templates", t, "--queries", q, "--out", str(out), *FAST, "epochs=2",
                 "augment=true"]) == 0
    rec = json.loads((out / "config.json").read_text())
    assert rec["model"] == {"name": "base", "input_size": 32, "feature_dim": 16, "grid": None}
    assert rec["train"]["augment"] is True and rec["schema_version"].startswith("1.")
    assert rec["banks"][t] == ckpt.sha256_file(t)
    state = torch.load(out / "state.pt", weights_only=True)
    assert state["epoch"] == 2 and state["step"] > 0
    m = read_metrics(out)
    assert m[0]["kind"] == "data" and m[0]["pairs"] == 2 * 16
    assert any(r["kind"] == "train" and "pairs_per_s" in r for r in m)


def test_resume_equals_uninterrupted_and_reload_reproduces(tmp_path, tiny):
    _, t, q = tiny
    common = ["--templates", t, "--queries", q, *FAST, "augment=true"]
    assert main(common + ["--out", str(tmp_path / "a"), "epochs=2"]) == 0
    assert main(common + ["--out", str(tmp_path / "b"), "epochs=1"]) == 0
    assert main(common + ["--out", str(tmp_path / "b"), "epochs=2", "--resume"]) == 0
    a = ckpt.load_model(tmp_path / "a")
    b = ckpt.load_model(tmp_path / "b")
    x = torch.rand(3, 3, 32, 32)
    with torch.no_grad():
        fa, fb = a(x), b(x)
    assert torch.allclose(fa, fb, atol=1e-5)
    # save -> reload reproduces the same features exactly
    ckpt.save(tmp_path / "c", a, {"train": {}})
    with torch.no_grad():
        assert torch.equal(ckpt.load_model(tmp_path / "c")(x), fa)


def test_checkpoint_refuses_other_arch_and_schema(tmp_path, tiny):
    from matcher.nets.models import build_model

    ckpt.save(tmp_path / "r", build_model("base", input_size=32), {"train": {}})
    with pytest.raises(ckpt.CheckpointError, match="'base' network, expected 'resnet18'"):
        ckpt.load_model(tmp_path / "r", expect="resnet18")
    cfg = json.loads((tmp_path / "r" / "config.json").read_text())
    cfg["schema_version"] = "2.0.0"
    (tmp_path / "r" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ckpt.CheckpointError, match="schema 2.0.0"):
        ckpt.load_model(tmp_path / "r")
    cfg["schema_version"] = "1.0.0"
    cfg["model"]["feature_dim"] = 8
    (tmp_path / "r" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ckpt.CheckpointError, match="do not fit"):
        ckpt.load_model(tmp_path / "r")


def test_self_pairs_and_global_triplet(tmp_path, tiny):
    _, t, _ = tiny
    out = tmp_path / "s"
    assert main(["--templates", t, "--queries", t, "--out", str(out), *FAST, "epochs=1",
                 "augment=true", "val_fraction=0.25"]) == 0
    m = read_metrics(out)
    assert m[0]["pairs"] == 24 and any("acc15" in r for r in m)
    assert main(["--templates", t, "--queries", t, "--out", str(tmp_path / "g"), *FAST,
                 "epochs=1", "model=base-global", "loss=triplet"]) == 0
    assert main(["--templates", t, "--queries", t, "--out", str(tmp_path / "g2"), *FAST,
                 "epochs=1", "model=base-global"]) == 0


# ------------------------------------------------------------------ learning
@pytest.mark.parametrize("amp", ["false", "true"])  # float32, and bf16 autocast
def test_training_lowers_loss_and_raises_acc15_on_unseen_objects(tmp_path, amp):
    """LINEMOD split1: objects 6, 8, 9 train (seen), 1 and 2 validate (unseen)."""
    objs = (1, 2, 6, 8, 9)
    t = trainbanks.write(tmp_path / "t.h5", objs, 32, level=2)
    q = trainbanks.write(tmp_path / "q.h5", objs, 32, level=2, queries=True, seed=5,
                         noise=0.35)
    out = tmp_path / "run"
    assert main(["--templates", str(t), "--queries", str(q), "--out", str(out),
                 "--dataset", "lm", "--split", "split1", "input_size=32", "batch_size=32",
                 "warmup_iters=5", "lr=1e-3", "epochs=3", "progress=false", "log_every=1",
                 "augment=true", "seed=0", f"amp={amp}"]) == 0
    m = read_metrics(out)
    assert m[0]["train_objects"] == [6, 8, 9] and m[0]["val_objects"] == [1, 2]
    vals = [r["acc15"] for r in m if "acc15" in r]
    losses = [r["loss"] for r in m if r["kind"] == "train"]
    assert np.mean(losses[-3:]) < np.mean(losses[:3]) - 0.5
    assert vals[-1] >= vals[0] + 0.15, vals


# ------------------------------------------------------------------ torchrun
def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_torchrun_two_processes(tmp_path, tiny):
    _, t, q = tiny
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_port", str(_free_port()), "-m", "matcher.train", "--templates", t,
           "--queries", q, "--out", str(out), *FAST, "batch_size=8", "epochs=1"]
    env = {**__import__("os").environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    m = read_metrics(out)
    assert m[0]["world"] == 2 and m[0]["batch_per_process"] == 8
    assert (out / "model.safetensors").is_file()
    ckpt.load_model(out)


def test_resume_refuses_other_architecture_and_missing_state(tmp_path, tiny, capsys):
    _, t, q = tiny
    out = tmp_path / "o"
    args = ["--templates", t, "--queries", q, "--out", str(out), *FAST]
    assert main(args + ["--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert main(args + ["epochs=1", "max_steps=1"]) == 0
    assert main(args + ["--resume", "model=resnet18", "epochs=2"]) == 2
    assert "holds a 'base' network" in capsys.readouterr().err


def test_resume_mid_epoch_equals_uninterrupted(tmp_path, tiny):
    _, t, q = tiny
    common = ["--templates", t, "--queries", q, *FAST, "augment=true", "batch_size=8",
              "epochs=2"]
    assert main(common + ["--out", str(tmp_path / "a")]) == 0
    assert main(common + ["--out", str(tmp_path / "b"), "max_steps=3"]) == 0
    state = torch.load(tmp_path / "b" / "state.pt", weights_only=True)
    assert (state["epoch"], state["batch"], state["step"]) == (0, 3, 3)
    assert main(common + ["--out", str(tmp_path / "b"), "--resume", "max_steps=null"]) == 0
    assert trainbanks.same_outputs(tmp_path / "a", tmp_path / "b", 32)
    assert torch.load(tmp_path / "b" / "state.pt", weights_only=True)["step"] == 8


def test_swallowed_ctrl_c_stops_training_at_the_next_step(tmp_path, tiny, monkeypatch, capsys):
    """A SIGINT whose KeyboardInterrupt a weakref callback swallowed (h5py, torch: Python prints
    "Exception ignored" and goes on) was still recorded by the handler: the loop checks it
    every step and exits 130 keeping the last checkpoint (a run once went on after Ctrl-C);
    the resumed run equals an uninterrupted one."""
    import signal

    from matcher.training import loop
    from template_bank import interrupt

    _, t, q = tiny
    common = ["--templates", t, "--queries", q, *FAST, "augment=true", "epochs=3"]
    assert main(common + ["--out", str(tmp_path / "a")]) == 0
    step = loop._train_step

    def recorded_at_step_3(learner, *args):
        loss = step(learner, *args)
        if learner.step == 3:  # the handler ran, its KeyboardInterrupt was lost
            interrupt._requested = signal.SIGINT
        return loss

    monkeypatch.setattr(loop, "_train_step", recorded_at_step_3)
    assert main(common + ["--out", str(tmp_path / "b")]) == 130
    assert "--resume continues" in capsys.readouterr().err
    state = torch.load(tmp_path / "b" / "state.pt", weights_only=True)
    assert (state["epoch"], state["step"]) == (1, 2)  # epoch 1's checkpoint, not step 3
    monkeypatch.setattr(loop, "_train_step", step)
    assert main(common + ["--out", str(tmp_path / "b"), "--resume"]) == 0
    assert trainbanks.same_outputs(tmp_path / "a", tmp_path / "b", 32)


def test_synthetic_test_sets_are_refused_for_training(tmp_path, tiny, capsys):
    _, t, _ = tiny
    rows = trainbanks.render_rows((1, 2), 32, level=1, queries=True, seed=3)
    q = save_bank(tmp_path / "test_q.h5", "queries", bankgen.objects((1, 2)), rows,
                  config={"mode": "queries", "queries": {"purpose": "test"}},
                  producer="test", overwrite=True)
    assert main(["--templates", t, "--queries", str(q), "--out", str(tmp_path / "o"),
                 *FAST]) == 2
    assert "is a test set" in capsys.readouterr().err
    assert main(["--templates", t, "--queries", t, "--val-queries", str(q), "--out",
                 str(tmp_path / "v"), *FAST, "epochs=1"]) == 0  # validation is fine
