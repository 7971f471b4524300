"""The dynamics model f_d: data collection without fake transitions, fit, I/O and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cmba_opt.dynamics import DynamicsModel, load_dynamics
from cmba_opt.dynamics.data import collect, load_transitions
from cmba_opt.dynamics.fit import FitConfig, fit
from cmba_opt.dynamics.report import prediction_errors
from cmba_opt.errors import CmbaError
from cmba_opt.tasks import get_task


def test_collect_has_no_transition_across_a_reset_and_resumes_identically(tmp_path):
    task = get_task("Walker2d-2x3")  # random walkers fall every few dozen steps: many resets
    full = collect(task, "random", 1500, 0, tmp_path / "a", chunk=500, progress=False)
    part = collect(task, "random", 1000, 0, tmp_path / "b", chunk=500, progress=False)
    collect(task, "random", 1500, 0, part, chunk=500, progress=False)  # resume: only chunk 2 is new
    a, b = load_transitions(full, task), load_transitions(part, task)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert a["done"].sum() > 3
    # a stored transition is one env step: s2 of row i is never a reset state paired with a fallen s
    env = task.make_env()
    env.reset(seed=0)
    i = int(np.flatnonzero(a["done"])[0])
    assert a["s2"][i][0] < 0.8 or abs(a["s2"][i][1]) > 1.0  # Walker2d terminates on height/angle
    with pytest.raises(CmbaError, match="holds data with"):
        collect(task, "random", 1500, 1, full, chunk=500, progress=False)
    with pytest.raises(CmbaError, match="not HalfCheetah-2x3"):
        load_transitions(full, get_task("HalfCheetah-2x3"))


def test_fit_beats_persistence_and_resume_continues(tmp_path):
    task = get_task("HalfCheetah-2x3")
    d = collect(task, "random", 4000, 0, tmp_path / "d", chunk=2000, progress=False)
    data = load_transitions(d, task)
    cfg = FitConfig(epochs=2, hidden=(64, 64), test_size=800, select_samples=1000, lrs=(1e-3, 5e-3))
    model = fit(task, data, tmp_path / "fit", cfg, progress=False)
    errs = model.meta["holdout_errors"]
    assert errs["nmse"] < errs["persistence_nmse"]
    assert model.meta["fit"]["lr"] in (1e-3, 5e-3) and set(model.meta["fit"]["lr_sweep"]) == {"0.001", "0.005"}
    cfg3 = FitConfig(epochs=3, hidden=(64, 64), test_size=800, select_samples=1000, lrs=(1e-3, 5e-3))
    model3 = fit(task, data, tmp_path / "fit", cfg3, resume=True, progress=False)
    hist = json.loads((tmp_path / "fit" / "dynamics.json").read_text())["history"]
    assert [h["epoch"] for h in hist][:2] == [1, 2] and model3.meta["fit"]["lr"] == model.meta["fit"]["lr"]
    assert (tmp_path / "fit" / "first_epoch.json").exists()
    # a warm start keeps the model's normalisation and improves on it; cosine decay reaches lr 0
    cfg4 = FitConfig(epochs=1, hidden=(64, 64), test_size=800, select_samples=1000, lrs=(1e-4,),
                     init=str(tmp_path / "fit" / "dynamics"), lr_decay="cosine")  # fmt: skip
    tuned = fit(task, data, tmp_path / "tuned", cfg4, progress=False)
    assert torch.equal(tuned.net.in_mean, model3.net.in_mean) and torch.equal(tuned.net.out_std, model3.net.out_std)
    assert tuned.meta["holdout_errors"]["nmse"] <= model3.meta["holdout_errors"]["nmse"] * 1.01
    with pytest.raises(ValueError, match="hidden"):
        fit(task, data, tmp_path / "bad", FitConfig(epochs=1, init=cfg4.init), progress=False)


def test_save_load_validation_and_casadi_export(tmp_path):
    import casadi as ca

    task = get_task("Ant-4x2")
    torch.manual_seed(0)
    m = DynamicsModel.for_task(task, hidden=(32, 32))
    m.save(tmp_path / "dyn", {"note": "test"})
    back = load_dynamics(str(tmp_path / "dyn"), task)
    s, a = torch.randn(3, task.state_dim), torch.rand(3, task.act_dim) * 2 - 1
    torch.testing.assert_close(back(s, a), m(s, a))
    with pytest.raises(CmbaError, match="Ant-4x2"):
        load_dynamics(str(tmp_path / "dyn"), get_task("HalfCheetah-2x3"))
    with pytest.raises(CmbaError, match="neither"):
        load_dynamics(str(tmp_path / "missing"), task)
    xs, xa = ca.MX.sym("s", task.state_dim), ca.MX.sym("a", task.act_dim)
    f = ca.Function("f", [xs, xa], [m.to_casadi(xs, xa)])
    np.testing.assert_allclose(np.asarray(f(s[0].double().numpy(), a[0].double().numpy())).ravel(),
                               m(s[:1], a[:1])[0].detach().numpy(), rtol=1e-4, atol=1e-4)  # fmt: skip


def test_prediction_errors_of_persistence_itself():
    task = get_task("HalfCheetah-2x3")

    class Persist(torch.nn.Module):
        def forward(self, s, a):
            return s

    rng = np.random.default_rng(0)
    s = rng.normal(size=(500, 17))
    data = {"s": s, "a": rng.normal(size=(500, 6)), "s2": s + 0.1 * rng.normal(size=(500, 17))}
    e = prediction_errors(Persist(), data, task)
    assert e["nmse"] == pytest.approx(e["persistence_nmse"]) and e["target_nmse"] == pytest.approx(e["persistence_target_nmse"])
