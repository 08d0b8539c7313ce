"""The state transition autoencoder: KL formula, loss, conditioning, learning, quality, persistence."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from cea_ros.core.cea_config import STAConfig
from cea_ros.core.spaces import SpaceSpec
from cea_ros.core.sta import (
    ActionDeterminedMap,
    StateTransitionAutoencoder,
    kl_divergence,
    probe_actions,
    silhouette_score,
    sta_quality,
)

DISCRETE = SpaceSpec(obs_size=3, action_kind="discrete", action_n=3)


pytestmark = pytest.mark.usefixtures("one_thread")

BOX = SpaceSpec(obs_size=2, action_kind="box", action_low=(-2.0, 0.0), action_high=(2.0, 1.0))


def make(space: SpaceSpec = DISCRETE, **cfg: object) -> StateTransitionAutoencoder:
    return StateTransitionAutoencoder(space, STAConfig(**cfg), torch.Generator().manual_seed(0))


def test_kl_formula_by_hand() -> None:
    # mu = (1, 0), sigma^2 = (1, 4): ½[(1 + 1 - 0 - 1) + (0 + 4 - ln 4 - 1)] = ½(4 - ln 4)
    mu = torch.tensor([[1.0, 0.0]], dtype=torch.float64)
    logvar = torch.tensor([[0.0, math.log(4.0)]], dtype=torch.float64)
    assert float(kl_divergence(mu, logvar)) == pytest.approx(0.5 * (4.0 - math.log(4.0)), abs=1e-12)
    assert float(kl_divergence(torch.zeros(1, 3), torch.zeros(1, 3))) == 0.0  # q = prior
    q = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    assert float(kl_divergence(mu, logvar)) == pytest.approx(float(torch.distributions.kl_divergence(q, p).sum()))


def test_loss_is_half_squared_error_plus_kl() -> None:
    sta = make()
    obs = torch.rand(5, 3, generator=torch.Generator().manual_seed(1))
    nxt = obs + 1.0
    act = torch.tensor([[0.0], [1.0], [2.0], [1.0], [0.0]])
    with torch.no_grad():
        loss, recon, kl = sta.loss(obs, act, nxt, torch.Generator().manual_seed(9))
        cond = sta.condition(obs, act)
        mu, logvar = sta.encode(nxt - obs, cond)
        eps = torch.randn(mu.shape, generator=torch.Generator().manual_seed(9))
        d_hat = sta.decode(mu + eps * (0.5 * logvar).exp(), cond)
    assert float(recon) == pytest.approx(float(0.5 * ((d_hat - 1.0) ** 2).sum(1).mean()), rel=1e-6)
    assert float(kl) == pytest.approx(float(kl_divergence(mu, logvar).mean()), rel=1e-6)
    assert float(loss) == pytest.approx(float(recon + kl), rel=1e-6)


def test_condition_features() -> None:
    sta = make()
    assert sta.condition(torch.zeros(2, 3), torch.tensor([[2.0], [0.0]])).tolist() == [[0, 0, 1], [1, 0, 0]]
    box = make(BOX)
    assert box.encode_action(torch.tensor([[2.0, 0.5], [-2.0, 0.0]])).tolist() == [[1.0, 0.0], [-1.0, -1.0]]
    with_state = make(BOX, condition_on_state=True)
    c = with_state.condition(torch.tensor([[7.0, 8.0]]), torch.tensor([[0.0, 1.0]]))
    assert c.tolist() == [[0.0, 1.0, 7.0, 8.0]]
    assert make().latent == 3 and make(latent=5).latent == 5  # latent = obs size by default


def _toy(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``s' = s + 0.5 e_a``: the state change depends on the action only."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, 3, generator=g)
    act = torch.randint(0, 3, (n, 1), generator=g).float()
    nxt = obs + 0.5 * torch.nn.functional.one_hot(act[:, 0].long(), 3).float()
    return obs, act, nxt


def test_sta_learns_action_effects_and_quality_is_measured() -> None:
    torch.manual_seed(1234)  # would only matter if the STA used the global RNG; it must not
    sta = make()
    obs, act, nxt = _toy(600, 0)
    before = sta_quality(sta, *_toy(200, 1), torch.Generator().manual_seed(0))
    sta.fit(obs, act, nxt, 600, torch.Generator().manual_seed(1))
    h_obs, h_act, h_next = _toy(200, 1)  # held out
    q = sta_quality(sta, h_obs, h_act, h_next, torch.Generator().manual_seed(2))
    assert q["recon_mse"] < 0.01 < before["recon_mse"]
    assert q["silhouette"] > 0.8 > before["silhouette"]
    d = sta.sample(torch.zeros(3, 3), torch.tensor([[0.0], [1.0], [2.0]]), torch.Generator().manual_seed(3))
    assert torch.allclose(d, 0.5 * torch.eye(3), atol=0.15)


def test_training_is_seeded_and_ignores_the_global_rng() -> None:
    obs, act, nxt = _toy(64, 0)
    outs = []
    for global_seed in (1, 2):
        torch.manual_seed(global_seed)
        sta = make()
        sta.fit(obs, act, nxt, 20, torch.Generator().manual_seed(5))
        outs.append(sta.sample(obs[:4], act[:4], torch.Generator().manual_seed(6)))
    assert torch.equal(outs[0], outs[1])


def test_standardize_option_fits_mean_and_std() -> None:
    sta = make(standardize=True)
    obs = torch.zeros(4, 3)
    nxt = torch.tensor([[1.0, 0, 10], [3.0, 0, 10], [1.0, 0, 30], [3.0, 0, 30]])
    sta.fit_standardization(obs, nxt)
    assert sta.d_mean.tolist() == [2.0, 0.0, 20.0]
    assert sta.d_std[0] == 1.0 and sta.d_std[2] == 10.0 and sta.d_std[1] > 0  # no division by zero
    plain = make()
    plain.fit_standardization(obs, nxt)
    assert plain.d_mean.tolist() == [0.0, 0.0, 0.0]  # off by default (the paper)


def test_silhouette_by_hand() -> None:
    # groups {0, 1} and {4, 5} on a line: s = 7/9 at the outer points, 5/7 at the inner ones
    x = torch.tensor([[0.0], [1.0], [4.0], [5.0]])
    assert silhouette_score(x, torch.tensor([0, 0, 1, 1])) == pytest.approx((7 / 9 + 5 / 7) / 2)
    # a point alone in its group scores 0: (0.8 + 0.75 + 0) / 3
    x2 = torch.tensor([[0.0], [1.0], [5.0]])
    assert silhouette_score(x2, torch.tensor([3, 3, 7])) == pytest.approx((0.8 + 0.75) / 3)
    # overlapping groups score about zero or below
    assert silhouette_score(torch.tensor([[0.0], [1.0], [0.0], [1.0]]), torch.tensor([0, 0, 1, 1])) <= 0.0
    with pytest.raises(ValueError):
        silhouette_score(x, torch.zeros(4))


def test_probe_actions() -> None:
    assert probe_actions(DISCRETE).tolist() == [[0.0], [1.0], [2.0]]
    grid = probe_actions(BOX, per_dim=2)
    assert grid.tolist() == [[-2.0, 0.0], [-2.0, 1.0], [2.0, 0.0], [2.0, 1.0]]


def test_action_determined_map_by_hand() -> None:
    m = ActionDeterminedMap((0, 1), n_actions=3)
    nxt = torch.tensor([[1.0, 0.0, 5.0], [0.0, 1.0, 6.0], [1.0, 0.0, 7.0], [0.0, 0.0, 8.0]])
    m.update(torch.tensor([0.0, 1.0, 0.0, 1.0]), nxt)  # after action 1 the phase held once (min green)
    assert m.table()[0].tolist() == [1.0, 0.0]
    assert m.table()[1].tolist() == [0.0, 0.5]
    assert bool(torch.isnan(m.table()[2]).all())  # never seen
    cf = torch.full((3, 3), 9.0)
    m.apply(cf, torch.tensor([1.0, 0.0, 2.0]))
    assert cf.tolist() == [[0.0, 0.5, 9.0], [1.0, 0.0, 9.0], [9.0, 9.0, 9.0]]
    m2 = ActionDeterminedMap((0, 1), n_actions=3)
    m2.load_state_dict(m.state_dict())
    assert torch.equal(m2.counts, m.counts)


def test_payload_round_trip_with_weights_only(tmp_path: Path) -> None:
    sta = make(BOX)
    obs = torch.rand(32, 2, generator=torch.Generator().manual_seed(0))
    sta.fit(obs, torch.zeros(32, 2), obs + 1, 5, torch.Generator().manual_seed(0))
    path = tmp_path / "sta.pt"
    torch.save(sta.to_payload(extra={"env": "toy"}), path)
    payload = torch.load(path, weights_only=True)
    fresh = StateTransitionAutoencoder(BOX, STAConfig(), torch.Generator().manual_seed(99))
    fresh.load_payload(payload)
    a = sta.sample(obs[:4], torch.zeros(4, 2), torch.Generator().manual_seed(1))
    b = fresh.sample(obs[:4], torch.zeros(4, 2), torch.Generator().manual_seed(1))
    assert torch.equal(a, b)
    other = StateTransitionAutoencoder(BOX, STAConfig(hidden=64), torch.Generator())
    with pytest.raises(ValueError, match="hidden"):
        other.load_payload(payload)


def test_train_sta_script_writes_a_loadable_payload(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cea_app.train_sta import main

    out = tmp_path / "sta.pt"
    assert main(["--env", "fake", "--steps", "200", "--updates", "200", "--out", str(out)]) == 0
    payload = torch.load(out, weights_only=True)
    assert payload["env"] == "fake" and set(payload["quality"]) == {"recon_mse", "silhouette"}
    assert main(["--env", "nope", "--steps", "200", "--out", str(out)]) == 2
    assert main(["--env", "fake", "--steps", "3", "--out", str(out)]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["--env", "fake", "--steps", "x", "--out", str(out)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert all(line.startswith("cea-train-sta: error:") for line in err)
