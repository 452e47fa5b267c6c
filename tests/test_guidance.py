"""Cost guidance and fixed agents inside the compiled DDIM sampler (``epd_jax.guidance``): weight 0
is the unguided sampler bit for bit, weights and goals are traced (one compile), the x0 mode never
differentiates the network (and the full mode does), collision guidance separates colliding
samples, fixed agents hold their given futures exactly and condition the others, both
representations, and the configuration / scene errors.

One tiny random model (hidden 16, one denoiser layer) on the parity scene S1 cut to 12 agents;
every sampler is compiled once per module."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import parity_record
from flax import nnx
from test_sampler import TINY

from epd_jax import features, geometry, guidance, guidance_costs, sampler, train
from epd_jax import model as model_lib
from epd_jax.config import replace

S, K = 8, 5
COSTS = ("collision", "offroad", "goal")
INNER = 3
# Collision on every step: the tiny random model's futures collide for single 0.1 s steps, which
# the default stride of 3 steps does not see (trained models' collisions last longer: BENCHMARKS
# "Guidance", stride 1 and 3 give the same rates).
GX0 = guidance.GuidanceConfig(
    costs=COSTS,
    mode="x0",
    inner_steps=INNER,
    max_step=2.0,
    fix_agents=True,
    cost_params={"collision": {"step_stride": 1}},
)
GFULL = guidance.GuidanceConfig(costs=COSTS, mode="full", fix_agents=True)
FIXED = "4"  # a moving, valid agent of S1 (neither focal nor AV)
LINE_SPEED = 8.0  # m/s of the given straight-line future


def _record(max_agents=12, max_map=40):
    rec = parity_record("S1", max_agents, max_map)
    a = len(rec["agent_valid"])
    rec["agent_ids"] = np.array([str(i) for i in range(a)])
    rec["focal_index"] = np.int32(0)
    rec["av_index"] = np.int32(1)
    rec["scenario_id"] = "S1"
    return rec


def _counted(fn):
    traces = {"n": 0}

    def counted(*args):
        traces["n"] += 1
        return fn(*args)

    return jax.jit(counted), traces


@pytest.fixture(scope="module")
def poly():
    model = model_lib.EPDiffuser(TINY.model, nnx.Rngs(1))
    gd, params, rest = train.split_model(model)
    rec = _record()
    fields = features.stack_fields([rec])
    return {"gd": gd, "p": (params, rest), "rec": rec, "fields": fields, "key": jax.random.key(0)}


@pytest.fixture(scope="module")
def unguided(poly):
    raw = sampler.make_sample_fn(poly["gd"], TINY, S, K, jit=False)
    out = jax.device_get(jax.jit(raw)(poly["p"], poly["fields"], poly["key"]))
    return raw, out


@pytest.fixture(scope="module")
def x0_mode(poly):
    raw = sampler.make_sample_fn(poly["gd"], TINY, S, K, jit=False, guidance=GX0)
    fn, traces = _counted(raw)
    return raw, fn, traces


@pytest.fixture(scope="module")
def full_mode(poly):
    raw = sampler.make_sample_fn(poly["gd"], TINY, S, K, jit=False, guidance=GFULL)
    return raw, jax.jit(raw)


def _guide(rec, gcfg, weights=None, model_cfg=TINY.model, **kw):
    return guidance.guide_inputs([rec], guidance.GuidanceSpec(gcfg, weights or {}, **kw), model_cfg)


def _run(fn, poly, g):
    return jax.device_get(fn(poly["p"], poly["fields"], poly["key"], None, g))


def _collision(out, scene, agents=None):
    fut = {
        "traj": jnp.asarray(out["traj_scene"][0]),
        "heading": jnp.asarray(out["heading_scene"][0]),
    }
    return np.asarray(guidance_costs.collision(fut, scene, agents=agents))


def _scene0(g):
    return jax.tree.map(lambda x: x[0], g.scene)


def _bernstein(x0, degree=6, steps=60):
    """(..., 2 degree) control-point differences -> (..., steps, 2) agent-frame positions, written
    out: c0 = 0, c_k = sum of the first k differences, p(tau) = sum_k C(n, k) tau^k (1 - tau)^(n-k)
    c_k at tau = 0.1 s / 6 s .. 1."""
    d = np.asarray(x0, np.float64).reshape(x0.shape[:-1] + (degree, 2))
    cps = np.concatenate([np.zeros(d.shape[:-2] + (1, 2)), np.cumsum(d, axis=-2)], -2)
    tau = np.arange(1, steps + 1) / steps
    b = np.stack(
        [math.comb(degree, k) * tau**k * (1 - tau) ** (degree - k) for k in range(degree + 1)], -1
    )
    return np.einsum("tp,...pc->...tc", b, cps)


def _to_scene(local, rec, row):
    """Agent-frame (..., T, 2) positions of agent ``row`` -> scene frame, float64."""
    x, y, th = np.asarray(rec["agent_x"], np.float64)[row, -1, :3]
    c, s = np.cos(th), np.sin(th)
    return np.stack(
        [c * local[..., 0] - s * local[..., 1] + x, s * local[..., 0] + c * local[..., 1] + y], -1
    )


def _focal_goal(rec, scene_xy=(30.0, 5.0)):
    """A goal for the focal agent at ``scene_xy`` (scene frame: 30 m ahead of it), as a global
    ``Goal`` and the scene-frame point."""
    scene_goal = np.asarray(scene_xy, np.float64)
    xy = geometry.from_frame(scene_goal, rec["global_origin"], float(rec["global_theta"]))
    return guidance.Goal("focal", (float(xy[0]), float(xy[1]))), scene_goal


def _line(rec, row, speed=LINE_SPEED, direction=0.7, steps=60):
    """(steps, 2) global straight line from agent ``row``'s current position, ``speed`` m/s along the
    global angle ``direction``."""
    p0 = geometry.from_frame(
        np.asarray(rec["agent_x"], np.float64)[row, -1, :2],
        np.asarray(rec["global_origin"], np.float64),
        float(rec["global_theta"]),
    )
    t = 0.1 * np.arange(1, steps + 1)
    return p0 + speed * t[:, None] * np.array([np.cos(direction), np.sin(direction)])


# ---------------------------------------------------------------------------------------------
# 1-2: weight 0 is bitwise the unguided sampler; weights and goals are traced
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["x0", "full"])
def test_weight_zero_is_the_unguided_sampler_bit_for_bit(poly, unguided, x0_mode, full_mode, mode):
    _, want = unguided
    fn = x0_mode[1] if mode == "x0" else full_mode[1]
    gcfg = GX0 if mode == "x0" else GFULL
    got = _run(fn, poly, _guide(poly["rec"], gcfg, dict.fromkeys(COSTS, 0.0)))
    for k in ("x0", "traj_scene", "traj_global"):
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    # the same compiled function does guide (the comparison is not vacuous)
    moved = _run(fn, poly, _guide(poly["rec"], gcfg, {"collision": 10.0}))
    assert np.abs(moved["x0"] - want["x0"]).max() > 1e-2


def test_weights_and_goals_do_not_retrace(poly, unguided, x0_mode):
    _, fn, traces = x0_mode
    rec = poly["rec"]
    outs = [_run(fn, poly, _guide(rec, GX0, {"collision": w})) for w in (0.0, 1.0, 10.0)]
    goal, scene_goal = _focal_goal(rec)
    to_goal = _run(fn, poly, _guide(rec, GX0, {"goal": 1.0}, goals=(goal,)))
    assert traces["n"] == 1  # one compile for every weight and goal
    for a, b in ((0, 1), (1, 2), (0, 2)):
        assert np.abs(outs[a]["x0"] - outs[b]["x0"]).max() > 1e-2, (a, b)
    np.testing.assert_array_equal(outs[0]["x0"], unguided[1]["x0"])
    # goal guidance (traced goal position) pulls the focal agent's 6 s position to the goal
    d_un = np.linalg.norm(unguided[1]["traj_scene"][0, :, 0, -1] - scene_goal, axis=-1)
    d_go = np.linalg.norm(to_goal["traj_scene"][0, :, 0, -1] - scene_goal, axis=-1)
    assert np.all(d_go < d_un - 1.0), (d_un, d_go)


# ---------------------------------------------------------------------------------------------
# 3: the x0 mode differentiates only the cost; the full mode differentiates the network
# ---------------------------------------------------------------------------------------------


def _sub_jaxprs(v):
    if hasattr(v, "eqns"):
        yield v
    elif hasattr(v, "jaxpr") and hasattr(v.jaxpr, "eqns"):  # ClosedJaxpr
        yield v.jaxpr
    elif isinstance(v, (tuple, list)):
        for x in v:
            yield from _sub_jaxprs(x)


def _count(jaxpr, prim="dot_general"):
    """Equations named ``prim`` in a jaxpr and (recursively) its scan / cond / pjit / custom_jvp
    bodies, each body counted once (not per iteration)."""
    n = 0
    for eqn in jaxpr.eqns:
        n += eqn.primitive.name == prim
        for v in eqn.params.values():
            for sub in _sub_jaxprs(v):
                n += _count(sub, prim)
    return n


def _cond_branches(jaxpr):
    """(false, true) branch jaxprs of the first ``cond`` in a jaxpr (searched recursively)."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "cond":
            return tuple(b.jaxpr for b in eqn.params["branches"])
        for v in eqn.params.values():
            for sub in _sub_jaxprs(v):
                found = _cond_branches(sub)
                if found:
                    return found
    return ()


def _scan_bodies(jaxpr):
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            yield eqn.params["jaxpr"].jaxpr
        for v in eqn.params.values():
            for sub in _sub_jaxprs(v):
                yield from _scan_bodies(sub)


def test_x0_mode_has_no_backward_pass_through_the_network(poly, unguided, x0_mode, full_mode):
    rec, p, fields, key = poly["rec"], poly["p"], poly["fields"], poly["key"]
    g = _guide(rec, GX0, {"collision": 1.0})
    n_un = _count(jax.make_jaxpr(unguided[0])(p, fields, key).jaxpr)
    # the program as it runs with a weight > 0: all of it but the all-weights-0 branch
    jx0 = jax.make_jaxpr(x0_mode[0])(p, fields, key, None, g).jaxpr
    jfull = jax.make_jaxpr(full_mode[0])(p, fields, key, None, g).jaxpr
    (off_x0, on_x0), (off_full, _) = _cond_branches(jx0), _cond_branches(jfull)
    n_x0 = _count(jx0) - _count(off_x0)
    n_full = _count(jfull) - _count(off_full)
    # the all-weights-0 branch is the unguided sampler's work: no cost, no extra network pass
    outside = _count(jx0) - _count(off_x0) - _count(on_x0)
    assert outside + _count(off_x0) == n_un
    assert _count(off_x0, "top_k") == 0 and _count(off_full, "top_k") == 0
    assert _count(on_x0, "top_k") > 0  # the collision cost's neighbour search
    # the denoiser's matmuls: the unguided reverse loop's scan body is one network call
    (body,) = [b for b in _scan_bodies(jax.make_jaxpr(unguided[0])(p, fields, key).jaxpr)]
    n_net = _count(body)

    # the cost gradient alone, built as the sampler builds it (vmapped over the scene axis)
    inputs = features.batch_inputs(fields, TINY.model)
    a = len(rec["agent_valid"])

    def cost_grad(y, pos, head, g1):
        def c(y):
            futs = guidance.scene_futures(y, pos, head, TINY.model)
            return jnp.sum(guidance.weighted_cost(futs, g1, GX0))

        return jax.grad(c)(y)

    y = jnp.zeros((1, S, a, TINY.model.x_dim), jnp.float32)
    n_cost = _count(
        jax.make_jaxpr(jax.vmap(cost_grad))(
            y, inputs["agent_pos"], inputs["agent_heading"], g
        ).jaxpr
    )
    assert n_net >= 10 and n_cost >= 1
    # x0 mode: exactly INNER cost gradients more than the unguided sampler, no network matmul
    assert n_x0 - n_un == INNER * n_cost, (n_x0, n_un, n_cost, n_net)
    # full mode (one inner step): a backward pass through the network (>= one matmul per
    # forward matmul), and its forward pass only once (jax.vjp gives eps and the pullback)
    assert n_net <= n_full - n_un - n_cost < 2 * n_net, (n_full, n_un, n_cost, n_net)


def test_last_steps_guides_only_those_steps(poly, unguided):
    """``last_steps=2`` of 5: the reverse loop is an unguided scan of 3 steps (the unguided
    sampler's body, no cost gradient) followed by a guided scan of 2."""
    rec, p, fields, key = poly["rec"], poly["p"], poly["fields"], poly["key"]
    gcfg = guidance.GuidanceConfig(costs=("collision",), mode="x0", last_steps=2)
    raw = sampler.make_sample_fn(poly["gd"], TINY, S, K, jit=False, guidance=gcfg)
    g = _guide(rec, gcfg, {"collision": 1.0})
    jaxpr = jax.make_jaxpr(raw)(p, fields, key, None, g).jaxpr
    (un_body,) = list(_scan_bodies(jax.make_jaxpr(unguided[0])(p, fields, key).jaxpr))
    lengths, bodies = [], []

    def walk(jx):
        for eqn in jx.eqns:
            if eqn.primitive.name == "scan":
                lengths.append(eqn.params["length"])
                bodies.append(eqn.params["jaxpr"].jaxpr)
            for v in eqn.params.values():
                for sub in _sub_jaxprs(v):
                    walk(sub)

    walk(_cond_branches(jaxpr)[1])  # the branch that runs when a weight is > 0
    loops = [(n, b) for n, b in zip(lengths, bodies) if _count(b) >= _count(un_body)]
    assert [n for n, _ in loops] == [K - 2, 2], lengths
    assert _count(loops[0][1]) == _count(un_body)  # the unguided steps: the network only
    assert _count(loops[1][1], "top_k") >= 1 and _count(loops[0][1], "top_k") == 0


# ---------------------------------------------------------------------------------------------
# 4: collision guidance separates colliding samples
# ---------------------------------------------------------------------------------------------


def test_collision_guidance_separates_colliding_samples(poly, unguided, x0_mode):
    _, fn, _ = x0_mode
    rec = poly["rec"]
    un = unguided[1]
    g = _guide(rec, GX0, {"collision": 10.0})
    scene = _scene0(g)
    guided = _run(fn, poly, g)
    c_un, c_go = _collision(un, scene), _collision(guided, scene)
    hit = c_un > 0.1
    assert hit.sum() >= 2, f"the unguided samples must collide: {c_un}"  # not vacuous
    assert np.all(c_go[hit] < 1e-3), (c_un, c_go)
    assert np.all(c_go <= c_un + 1e-3)
    # the pairs that overlapped are further apart at their closest
    a = len(rec["agent_valid"])
    pairs = [(i, j) for i in range(a) for j in range(i + 1, a)]
    masks = np.zeros((len(pairs), a), bool)
    for n, (i, j) in enumerate(pairs):
        masks[n, [i, j]] = True
    pair_cost = jax.jit(
        jax.vmap(
            lambda tr, hd, m: guidance_costs.collision(
                {"traj": tr, "heading": hd}, scene, agents=m
            ),
            (None, None, 0),
        )
    )
    pc = np.asarray(pair_cost(un["traj_scene"][0], un["heading_scene"][0], masks))  # (P, S)
    np.testing.assert_allclose(pc.sum(0), c_un, rtol=1e-4, atol=1e-4)  # pairs add up
    checked = 0
    for n, s in zip(*np.nonzero(pc > 0.1)):
        i, j = pairs[n]

        def closest(out):
            tr = out["traj_scene"][0, s]
            return np.linalg.norm(tr[i] - tr[j], axis=-1).min()

        assert closest(guided) > closest(un), (s, i, j, closest(un), closest(guided))
        checked += 1
    assert checked >= 2


# ---------------------------------------------------------------------------------------------
# 5: fixed agents
# ---------------------------------------------------------------------------------------------


def test_fixed_agents_hold_their_futures_and_condition_the_others(poly, x0_mode):
    _, fn, traces = x0_mode
    rec, cfg = poly["rec"], TINY.model
    row = guidance.agent_row(rec, FIXED)
    av = guidance.agent_row(rec, "av")
    log = guidance.logged_x0(rec, cfg)
    # the logged future (two agents fixed), also with collision guidance on
    for w in (0.0, 10.0):
        out = _run(fn, poly, _guide(rec, GX0, {"collision": w}, fix=(FIXED, "av")))
        for r in (row, av):
            np.testing.assert_allclose(
                out["x0"][0, :, r], np.broadcast_to(log[r], (S, 12)), atol=1e-4
            )
            want = _to_scene(_bernstein(log[r]), rec, r)
            np.testing.assert_allclose(
                out["traj_scene"][0, :, r], np.broadcast_to(want, (S, 60, 2)), atol=1e-4
            )
    logged = _run(fn, poly, _guide(rec, GX0, fix=(FIXED,)))
    # a given straight line (global frame): the degree-6 polynomial represents it exactly
    line = _line(rec, row)
    g_line = _guide(rec, GX0, fix=(FIXED,), fix_from={"S1": {FIXED: line}})
    np.testing.assert_array_equal(g_line.fix_mask[0], np.arange(len(log)) == row)
    np.testing.assert_array_equal(
        g_line.fix_x0[0, row], guidance.trajectory_to_x0(line, rec, row, cfg)
    )
    given = _run(fn, poly, g_line)
    err = np.abs(given["traj_global"][0, :, row] - line[None]).max()
    assert err < 1e-3, err
    line_scene = geometry.to_frame(line, rec["global_origin"], float(rec["global_theta"]))
    np.testing.assert_allclose(
        given["traj_scene"][0, :, row], np.broadcast_to(line_scene, (S, 60, 2)), atol=1e-4
    )
    # ... and the others see it: same key, a different fixed future -> different samples
    others = np.array(rec["agent_valid"], bool)
    others[row] = False
    diff = np.abs(given["x0"][0][:, others] - logged["x0"][0][:, others])
    assert diff.max() > 1e-3, diff.max()
    assert np.abs(given["x0"][0, :, row] - logged["x0"][0, :, row]).max() > 1.0
    assert traces["n"] == 1


# ---------------------------------------------------------------------------------------------
# 6: the sequence representation
# ---------------------------------------------------------------------------------------------

SEQ = replace(
    TINY,
    **{"model.representation": "sequence", "model.num_encoder_layers": 0, "model.dropout": 0.0},
)
GSEQ = guidance.GuidanceConfig(
    costs=("collision", "goal"), mode="x0", inner_steps=2, fix_agents=True
)


def test_sequence_representation(poly):
    rec, cfg = poly["rec"], SEQ.model
    model = model_lib.EPDiffuser(cfg, nnx.Rngs(2))
    gd, params, rest = train.split_model(model)
    p = {**poly, "p": (params, rest)}
    want = jax.device_get(sampler.make_sample_fn(gd, SEQ, S, K)(p["p"], p["fields"], p["key"]))
    fn = sampler.make_sample_fn(gd, SEQ, S, K, guidance=GSEQ)
    zero = _run(fn, p, _guide(rec, GSEQ, {"collision": 0.0}, model_cfg=cfg))
    assert zero["x0"].shape == (1, S, 12, 120)
    for k in ("x0", "traj_scene"):
        np.testing.assert_array_equal(zero[k], want[k], err_msg=k)
    goal, scene_goal = _focal_goal(rec)
    g = _guide(rec, GSEQ, {"collision": 10.0, "goal": 1.0}, goals=(goal,), model_cfg=cfg)
    guided = _run(fn, p, g)
    assert np.all(np.isfinite(guided["x0"]))
    d_un = np.linalg.norm(want["traj_scene"][0, :, 0, -1] - scene_goal, axis=-1)
    d_go = np.linalg.norm(guided["traj_scene"][0, :, 0, -1] - scene_goal, axis=-1)
    assert np.all(d_go < d_un - 1.0), (d_un, d_go)
    # fixed agents: the log (per-step displacements) and a given line, exactly
    row = guidance.agent_row(rec, FIXED)
    log = guidance.logged_x0(rec, cfg)
    out = _run(fn, p, _guide(rec, GSEQ, fix=(FIXED,), model_cfg=cfg))
    np.testing.assert_allclose(out["x0"][0, :, row], np.broadcast_to(log[row], (S, 120)), atol=1e-4)
    local = np.cumsum(np.asarray(log[row], np.float64).reshape(60, 2), 0)
    np.testing.assert_allclose(
        out["traj_scene"][0, :, row],
        np.broadcast_to(_to_scene(local, rec, row), (S, 60, 2)),
        atol=1e-4,
    )
    line = _line(rec, row, direction=-2.0)
    given = _run(fn, p, _guide(rec, GSEQ, fix_from={"S1": {FIXED: line}}, model_cfg=cfg))
    err = np.abs(given["traj_global"][0, :, row] - line[None]).max()
    assert err < 1e-3, err
    others = np.array(rec["agent_valid"], bool)
    others[row] = False
    assert np.abs(given["x0"][0][:, others] - out["x0"][0][:, others]).max() > 1e-3


# ---------------------------------------------------------------------------------------------
# 7: errors
# ---------------------------------------------------------------------------------------------


def test_scene_futures_heading_dir_is_the_decoded_heading():
    """``heading_dir`` (what the box costs read) is (cos, sin) of ``heading`` for moving agents and
    the current heading for stopped ones, with finite gradients at zero velocity."""
    rng = np.random.default_rng(3)
    a = 5
    x0 = rng.normal(0.0, 2.0, (2, a, TINY.model.x_dim)).astype(np.float32)
    x0[:, 1] = 0.0  # agent 1 stands still: zero velocity at every step
    pos = rng.normal(0.0, 10.0, (a, 2)).astype(np.float32)
    head = rng.uniform(-3.0, 3.0, a).astype(np.float32)
    f = guidance.scene_futures(jnp.asarray(x0), pos, head, TINY.model)
    hd, h = np.asarray(f["heading_dir"]), np.asarray(f["heading"])
    assert hd.shape == h.shape + (2,)
    np.testing.assert_allclose(hd[..., 0], np.cos(h), atol=2e-6)
    np.testing.assert_allclose(hd[..., 1], np.sin(h), atol=2e-6)
    np.testing.assert_allclose(hd[:, 1, :, 0], np.cos(head[1]), atol=1e-6)
    np.testing.assert_allclose(hd[:, 1, :, 1], np.sin(head[1]), atol=1e-6)
    grad = jax.grad(
        lambda v: jnp.sum(guidance.scene_futures(v, pos, head, TINY.model)["heading_dir"] ** 3)
    )(jnp.asarray(x0))
    assert np.all(np.isfinite(np.asarray(grad))) and np.all(np.asarray(grad)[:, 1] == 0.0)


def test_config_and_spec_errors():
    with pytest.raises(ValueError, match="'colision'"):
        guidance.GuidanceConfig(costs=("colision",))
    with pytest.raises(ValueError, match="mode.*'grad'"):
        guidance.GuidanceConfig(costs=("collision",), mode="grad")
    with pytest.raises(ValueError, match="'speed'.*not guided"):
        guidance.GuidanceConfig(costs=("collision",), cost_params={"speed": {"limit": 10.0}})
    with pytest.raises(ValueError, match="twice"):
        guidance.GuidanceConfig(costs=("collision", "collision"))
    with pytest.raises(ValueError, match="inner_steps"):
        guidance.GuidanceConfig(costs=("collision",), inner_steps=0)
    ok = guidance.GuidanceConfig(costs="speed", cost_params={"speed": {"limit": 10.0}})
    assert ok.costs == ("speed",) and ok.params == {"speed": {"limit": 10.0}}
    assert hash(ok) == hash(
        guidance.GuidanceConfig(costs=("speed",), cost_params={"speed": {"limit": 10.0}})
    )
    with pytest.raises(ValueError, match="'lane'"):
        guidance.GuidanceSpec(ok, {"lane": 1.0})
    with pytest.raises(ValueError, match="fix_agents"):
        guidance.GuidanceSpec(ok, fix=("focal",))


def test_guide_inputs_name_the_scene_and_agent():
    rec = _record(6, 10)
    rec["agent_valid"] = rec["agent_valid"].copy()
    rec["agent_valid"][3] = False  # an invalid agent cannot be held
    gcfg = guidance.GuidanceConfig(costs=("collision",), fix_agents=True)
    line = np.zeros((60, 2))
    for aid in ("missing", "3"):  # a given future for an agent the scene does not have
        spec = guidance.GuidanceSpec(gcfg, fix_from={"S1": {aid: line}})
        with pytest.raises(guidance.GuidanceError, match=rf"S1.*'{aid}'"):
            guidance.guide_inputs([rec], spec, TINY.model)
        spec = guidance.GuidanceSpec(gcfg, fix=(aid,), fix_from={"S1": {aid: line}})
        with pytest.raises(guidance.GuidanceError, match=rf"S1.*'{aid}'"):
            guidance.guide_inputs([rec], spec, TINY.model)
    # held on the log: a scene without the agent samples it freely (documented), the others held
    g = guidance.guide_inputs(
        [rec], guidance.GuidanceSpec(gcfg, fix=("missing", "3", "2")), TINY.model
    )
    np.testing.assert_array_equal(g.fix_mask[0], np.arange(6) == 2)
    np.testing.assert_array_equal(g.fix_x0[0, 2], guidance.logged_x0(rec, TINY.model)[2])
    assert np.all(g.fix_x0[0, np.arange(6) != 2] == 0.0)
    with pytest.raises(guidance.GuidanceError, match="shape"):
        guidance.trajectory_to_x0(np.zeros((30, 2)), rec, 0, TINY.model)
    with pytest.raises(ValueError, match="fix_from"):
        guidance.GuidanceSpec(gcfg, fix_from="logs")
