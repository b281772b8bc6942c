"""Adaptation to 1-10 demos, the plan as checkpoint buffers, fixed and closed-loop switching, `adapt_checkpoint`."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_maseil.bayes import alpaca, moca
from lerobot_maseil.policy import MaseilConfig, MaseilPolicy, SkillPlan, adapt
from lerobot_maseil.policy.adapt_checkpoint import adapt_checkpoint
from lerobot_maseil.tools.adapt import main
from tests.checkpoints import tiny_checkpoint

DS, DE, DA, N_OBJ = 9, 51, 9, 21


def make_policy(seed: int = 0, **overrides) -> MaseilPolicy:
    kwargs = dict(
        input_features={
            OBS_STATE: PolicyFeature(FeatureType.STATE, (DS,)),
            OBS_ENV_STATE: PolicyFeature(FeatureType.ENV, (DE,)),
        },
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (DA,))},
        device="cpu",
        chunk_size=24,
        max_run_length=12,
        n_skills=3,
        n_phi=6,
        segmenter_hidden_dims=[16],
        primitive_hidden_dims=[16],
        lstm_hidden_dim=8,
        lstm_n_layers=1,
        embedding_dim=4,
        min_segment_length=3,
        changepoint_threshold=0.3,
        segmentation_rule="k_segments",
        k_segments=3,
        n_object_dims=N_OBJ,  # the kitchen's layout: objects, then the goal
    )
    kwargs.update(overrides)
    torch.manual_seed(seed)
    return MaseilPolicy(MaseilConfig(**kwargs))


def make_demo(seed: int, length: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state, env = torch.randn(length, DS, generator=g), torch.randn(length, DE, generator=g)
    weights = torch.randn(3, DS, DA, generator=g)
    regime = (torch.arange(length) * 3) // length
    action = torch.einsum("td,tda->ta", state, weights[regime]) + 0.05 * torch.randn(length, DA, generator=g)
    return {OBS_STATE: state, OBS_ENV_STATE: env}, action


def reference_segments(policy: MaseilPolicy, obs: dict, action: torch.Tensor) -> list[tuple[int, int, int]]:
    """(start, end, MAP skill) of each segment of one demo, segmented alone (no padding) step by step."""
    model = policy.model
    state, env, a = obs[OBS_STATE][None], obs[OBS_ENV_STATE][None], action[None]
    mask = torch.ones(a.shape[:2], dtype=torch.bool)
    with torch.no_grad():
        ll = model.segmenter.log_predictive(model.segmenter_inputs(state, env), a, mask)
        cps = model.segment(ll, moca.run_length_filter(ll, model.segmenter.hazard_logit, mask), mask)[0]
        cuts = [0] + [t for t in range(1, len(action)) if cps[t]] + [len(action)]
        out = []
        for s, e in zip(cuts[:-1], cuts[1:]):
            seq = model.hierarchy_inputs(obs[OBS_STATE][s:e], obs[OBS_ENV_STATE][s:e], action[s:e])[None]
            _, (h, _) = model.lstm(seq)
            log_q = model.pcoc.forward()
            from lerobot_maseil.bayes import pcoc

            z = int(pcoc.class_log_posterior(log_q, model.pcoc.noise_var, model.projection(h[-1, 0])).argmax())
            out.append((s, e, z))
    return out


def conditioned(policy: MaseilPolicy, skill: int, pieces: list[tuple[dict, torch.Tensor, int, int]]) -> alpaca.Stats:
    """Head `skill` conditioned on the concatenation of demo pieces (obs, action, start, end)."""
    with torch.no_grad():
        phi = torch.cat(
            [
                policy.model.primitive_backbone(torch.cat([o[OBS_STATE][s:e], o[OBS_ENV_STATE][s:e]], -1))
                for o, _, s, e in pieces
            ]
        )
        y = torch.cat([a[s:e] for _, a, s, e in pieces])
        return alpaca.batch_posterior(policy.model.primitive_prior().head(skill), phi, y)


@pytest.mark.parametrize("conditioning", ["segment", "skill"])
def test_multi_demo_plan_matches_a_per_demo_loop(conditioning):
    policy = make_policy(head_conditioning=conditioning)
    demos = [make_demo(seed, length) for seed, length in ((1, 24), (2, 30), (3, 18))]
    plan = adapt(policy, [o for o, _ in demos], [a for _, a in demos])
    refs = [reference_segments(policy, o, a) for o, a in demos]
    assert all(len(r) == 3 for r in refs)  # k_segments: the same K in every demo, so majority + aligned segments
    for k in range(3):
        labels = [r[k][2] for r in refs]
        counts = {z: labels.count(z) for z in labels}
        best = max(counts.values())
        expected = labels[0] if counts[labels[0]] == best else max(counts, key=counts.get)
        assert int(plan.skills[k]) == expected
        assert int(plan.r_max[k]) == round(sum(r[k][1] - r[k][0] for r in refs) / 3)
        ends = [
            torch.cat([o[OBS_STATE][r[k][1] - 1], o[OBS_ENV_STATE][r[k][1] - 1, :N_OBJ]])
            for (o, _), r in zip(demos, refs)
        ]
        torch.testing.assert_close(plan.end_state[k], torch.stack(ends).mean(0))
        if conditioning == "segment":
            pieces = [(o, a, r[k][0], r[k][1]) for (o, a), r in zip(demos, refs)]
        else:
            pieces = [(o, a, s, e) for (o, a), r in zip(demos, refs) for s, e, z in r if z == expected]
        stats = conditioned(policy, expected, pieces)
        torch.testing.assert_close(plan.natural_mean[k], stats.natural_mean, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(plan.cov[k], stats.cov, rtol=1e-4, atol=1e-4)


def test_prior_conditioning_keeps_each_steps_skill_prior_and_the_same_plan():
    """head_conditioning="prior": the plan (skills, lengths, end states) is the one "segment" conditioning
    makes, and each step's head is exactly its skill's prior, untouched by the demo steps."""
    demos = [make_demo(seed, length) for seed, length in ((1, 24), (2, 30))]
    observations, actions = [o for o, _ in demos], [a for _, a in demos]
    conditioned = adapt(make_policy(head_conditioning="segment"), observations, actions)
    policy = make_policy(head_conditioning="prior")
    plan = adapt(policy, observations, actions)
    for name in ("skills", "r_max", "end_state"):
        torch.testing.assert_close(getattr(plan, name), getattr(conditioned, name))
    prior = alpaca.prior_stats(policy.model.primitive_prior().head(plan.skills))
    torch.testing.assert_close(plan.cov, prior.cov, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(plan.natural_mean, prior.natural_mean, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(conditioned.natural_mean, plan.natural_mean)


def test_aligned_conditioning_pools_each_demos_time_warped_copy_of_a_step():
    """A second demo that is the first played at half speed (every step twice): DTW aligns each copy with
    its original, so step k's head is conditioned on segment k of the first demo and both copies of it."""
    policy = make_policy(head_conditioning="aligned", max_run_length=20)
    obs, action = make_demo(1, 24)
    slow_obs = {k: v.repeat_interleave(2, 0) for k, v in obs.items()}
    plan = adapt(policy, [obs, slow_obs], [action, action.repeat_interleave(2, 0)])
    ref = reference_segments(policy, obs, action)
    assert plan.skills.tolist() == [z for _, _, z in ref]
    assert plan.r_max.tolist() == [round(1.5 * (e - s)) for s, e, _ in ref]  # mean of n and 2n aligned steps
    for k, (s, e, z) in enumerate(ref):
        stats = conditioned(policy, z, [(obs, action, s, e), (slow_obs, action.repeat_interleave(2, 0), 2 * s, 2 * e)])
        torch.testing.assert_close(plan.natural_mean[k], stats.natural_mean, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(plan.cov[k], stats.cov, rtol=1e-4, atol=1e-4)


def test_majority_vote_tie_break_and_demos_of_different_segment_counts(monkeypatch):
    policy = make_policy(n_skills=3)
    demos = [make_demo(seed, 24) for seed in (1, 2, 3)]
    labels = torch.tensor([0, 1, 2, 0, 2, 2, 1, 2, 0])  # per demo (3 segments each): majority [0, 2, x]
    monkeypatch.setattr(
        policy.model, "skill_log_posterior", lambda seg: torch.log(torch.nn.functional.one_hot(labels, 3) + 1e-9)
    )
    plan = adapt(policy, [o for o, _ in demos], [a for _, a in demos])
    assert plan.skills.tolist() == [0, 2, 2]  # position 2: 2, 2, 0 -> 2
    labels = torch.tensor([0, 1, 2, 1, 0, 0])  # two demos disagree everywhere but at nothing: first demo wins ties
    plan = adapt(policy, [o for o, _ in demos[:2]], [a for _, a in demos[:2]])
    assert plan.skills.tolist() == [0, 1, 2]
    # a demo of 7 steps gets only 2 segments (7 // min_segment_length): the plan is the first demo's
    short_obs, short_action = make_demo(4, 7)
    labels = torch.tensor([2, 1, 0, 0, 0])
    plan = adapt(policy, [demos[0][0], short_obs], [demos[0][1], short_action])
    ref = reference_segments(policy, *demos[0])
    assert plan.skills.tolist() == [2, 1, 0] and plan.r_max.tolist() == [e - s for s, e, _ in ref]


def test_modal_plan_demos_plan_from_the_demos_of_the_most_common_segment_count():
    policy = make_policy(plan_demos="modal")
    long_demo = make_demo(1, 24)  # 3 segments (k_segments)
    short = [make_demo(seed, 7) for seed in (4, 5)]  # 7 steps: 2 segments each (7 // min_segment_length)
    demos = [long_demo, *short]
    plan = adapt(policy, [o for o, _ in demos], [a for _, a in demos])
    refs = [reference_segments(policy, o, a) for o, a in short]
    assert [len(r) for r in refs] == [2, 2] and len(reference_segments(policy, *long_demo)) == 3
    assert len(plan.skills) == 2  # the two short demos make the plan; the first demo is left out
    for k in range(2):
        labels = [r[k][2] for r in refs]
        expected = labels[0] if labels.count(labels[0]) >= labels.count(labels[1]) else labels[1]
        assert int(plan.skills[k]) == expected
        assert int(plan.r_max[k]) == round(sum(r[k][1] - r[k][0] for r in refs) / 2)
        stats = conditioned(policy, expected, [(o, a, r[k][0], r[k][1]) for (o, a), r in zip(short, refs)])
        torch.testing.assert_close(plan.natural_mean[k], stats.natural_mean, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(plan.cov[k], stats.cov, rtol=1e-4, atol=1e-4)
    # A tie between counts goes to the earliest demo's: the same plan as "first".
    pair = [long_demo, short[0]]
    tied = adapt(policy, [o for o, _ in pair], [a for _, a in pair])
    first = adapt(make_policy(), [o for o, _ in pair], [a for _, a in pair])
    for name in ("skills", "r_max", "natural_mean", "cov"):
        torch.testing.assert_close(getattr(tied, name), getattr(first, name))
    with pytest.raises(ValueError, match="plan_demos"):
        make_policy(plan_demos="modal", head_conditioning="aligned")
    with pytest.raises(ValueError, match="plan_demos: expected one of"):
        make_policy(plan_demos="median")


def test_a_tempered_adaptation_counts_each_demo_step_as_one_over_t_of_an_observation():
    """Lambda_T - Lambda0 = (Lambda_1 - Lambda0) / T and Q_T - Q0 = (Q_1 - Q0) / T, per plan step."""
    demos = [make_demo(seed, 24) for seed in (1, 2)]
    plans = {}
    for temperature in (1.0, 4.0):
        policy = make_policy(adaptation_temperature=temperature)
        plans[temperature] = adapt(policy, [o for o, _ in demos], [a for _, a in demos])
    exact, tempered = plans[1.0], plans[4.0]
    assert exact.skills.tolist() == tempered.skills.tolist() and exact.r_max.tolist() == tempered.r_max.tolist()
    prior = alpaca.prior_stats(make_policy().model.primitive_prior().head(exact.skills))
    precision0 = torch.linalg.inv(prior.cov.double())
    for k in range(len(exact.skills)):
        gained = torch.linalg.inv(exact.cov[k].double()) - precision0[k]
        torch.testing.assert_close(
            torch.linalg.inv(tempered.cov[k].double()) - precision0[k], gained / 4, rtol=1e-3, atol=1e-3
        )
        torch.testing.assert_close(
            tempered.natural_mean[k] - prior.natural_mean[k],
            (exact.natural_mean[k] - prior.natural_mean[k]) / 4,
            rtol=1e-4,
            atol=1e-4,
        )
    with pytest.raises(ValueError, match="adaptation_temperature"):
        make_policy(adaptation_temperature=0.0)


def test_demo_count_and_shape_errors():
    policy = make_policy()
    obs, action = make_demo(1, 24)
    with pytest.raises(ValueError, match="1 to 10 demos"):
        adapt(policy, [obs] * 11, [action] * 11)
    with pytest.raises(ValueError, match="demo 1"):
        adapt(policy, [obs, obs], [action, action[:10]])


def test_plan_is_saved_reloaded_and_moved_with_the_policy(tmp_path):
    policy = make_policy(switching="closed_loop", switch_threshold=0.5)
    obs, action = make_demo(1, 24)
    plan = adapt(policy, obs, action)
    assert policy.plan is plan
    policy.save_pretrained(tmp_path)
    reloaded = MaseilPolicy.from_pretrained(tmp_path)
    assert reloaded.config.switching == "closed_loop" and reloaded.config.switch_threshold == 0.5
    for name in SkillPlan.__dataclass_fields__:
        torch.testing.assert_close(getattr(reloaded.plan, name), getattr(plan, name), rtol=0, atol=0)
    g = torch.Generator().manual_seed(0)
    for _ in range(30):
        batch = {OBS_STATE: torch.randn(2, DS, generator=g), OBS_ENV_STATE: torch.randn(2, DE, generator=g)}
        torch.testing.assert_close(reloaded.select_action(batch), policy.select_action(batch))
    moved = reloaded.to(torch.float64)  # .to() moves (here: casts) the plan with the weights
    assert moved.plan.cov.dtype == torch.float64 and moved.plan.skills.dtype == torch.long
    assert moved.plan.cov is moved.plan_buffers.cov
    # a trained, not adapted checkpoint reloads with an empty plan and says what to do
    fresh = make_policy()
    fresh.save_pretrained(tmp_path / "trained")
    trained = MaseilPolicy.from_pretrained(tmp_path / "trained")
    assert trained.plan is None
    with pytest.raises(RuntimeError, match="lerobot-maseil-adapt"):
        trained.select_action({OBS_STATE: torch.zeros(1, DS), OBS_ENV_STATE: torch.zeros(1, DE)})


def test_a_plan_adapted_before_the_effect_rule_loads_with_no_effect(tmp_path):
    """Checkpoints adapted before `effect` existed hold no such buffer: they load, with every step effect-free
    (so the effect rule runs them on fixed r_max)."""
    from safetensors.torch import load_file, save_file

    policy = make_policy()
    obs, action = make_demo(1, 24)
    plan = adapt(policy, obs, action)
    policy.save_pretrained(tmp_path)
    weights = load_file(tmp_path / "model.safetensors")
    del weights["plan_buffers.effect"]
    save_file(weights, tmp_path / "model.safetensors", metadata={"format": "pt"})
    reloaded = MaseilPolicy.from_pretrained(tmp_path)
    torch.testing.assert_close(reloaded.plan.effect, torch.zeros_like(plan.effect))
    torch.testing.assert_close(reloaded.plan.end_state, plan.end_state)


def hand_made_plan(policy: MaseilPolicy) -> SkillPlan:
    g = torch.Generator().manual_seed(7)
    n_phi, k = policy.config.n_phi, 3
    factor = torch.randn(k, n_phi, n_phi, generator=g) * 0.3
    return SkillPlan(
        skills=torch.tensor([2, 0, 1]),
        cov=factor @ factor.transpose(-1, -2) + torch.eye(n_phi),
        natural_mean=torch.randn(k, n_phi, DA, generator=g),
        noise_var=torch.rand(k, DA, generator=g) + 0.1,
        r_max=torch.tensor([4, 3, 5]),
        end_state=torch.stack([torch.full((DS + N_OBJ,), v) for v in (1.0, 2.0, 3.0)]),
        effect=_effect_rows({0: (DS + 2, 1.0), 2: (DS + 5, -1.0)}),  # step 1 moved no object at its end
    )


def _effect_rows(rows: dict[int, tuple[int, float]], k: int = 3) -> torch.Tensor:
    effect = torch.zeros(k, DS + N_OBJ)
    for step, (dim, sign) in rows.items():
        effect[step, dim] = sign
    return effect


def expected_action(policy: MaseilPolicy, plan: SkillPlan, batch: dict, steps: list[int]) -> torch.Tensor:
    with torch.no_grad():
        phi = policy.model.primitive_backbone(torch.cat([batch[OBS_STATE], batch[OBS_ENV_STATE]], -1))
    rows = []
    for b, k in enumerate(steps):
        mean, _ = alpaca.predictive(alpaca.Stats(plan.cov[k], plan.natural_mean[k]), plan.noise_var[k], phi[b])
        rows.append(mean)
    return torch.stack(rows)


def observation(values: list[float], g: torch.Generator) -> dict[str, torch.Tensor]:
    """A batch whose robot + object state sits at `values` (one per environment) plus small noise; the goal part
    of the environment state is random (the rule must ignore it)."""
    v = torch.tensor(values)[:, None]
    state = v + 0.01 * torch.randn(len(values), DS, generator=g)
    env = torch.cat(
        [
            v + 0.01 * torch.randn(len(values), N_OBJ, generator=g),
            5 * torch.randn(len(values), DE - N_OBJ, generator=g),
        ],
        -1,
    )
    return {OBS_STATE: state, OBS_ENV_STATE: env}


def test_fixed_switching_runs_each_skill_r_max_steps_in_every_environment():
    policy = make_policy(switching="fixed")
    plan = hand_made_plan(policy)
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(1)
    schedule = [0] * 4 + [1] * 3 + [2] * 8  # 4 + 3 steps, then the last skill runs on
    for k in schedule:
        batch = observation([1.0, 3.0], g)  # the state does not matter to the fixed rule
        torch.testing.assert_close(policy.select_action(batch), expected_action(policy, plan, batch, [k, k]))
    policy.reset()
    batch = observation([0.0, 0.0], g)
    torch.testing.assert_close(policy.select_action(batch), expected_action(policy, plan, batch, [0, 0]))


def test_closed_loop_switches_when_the_segment_end_is_reached_or_on_time_out():
    policy = make_policy(switching="closed_loop", switch_threshold=0.1, switch_timeout=2.0)
    plan = hand_made_plan(policy)
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(2)
    # env 0 observes skill 0's end state (1.0) at step 1 and skill 1's (2.0) at step 3: it acts with the next
    # skill from that step on. Env 1 never reaches anything: time-outs after 2 x r_max = 8, then 6 steps.
    trajectory_0 = [0.0, 1.0, 0.0, 2.0, 0.0, 0.0, 0.0]
    expected_0 = [0, 1, 1, 2, 2, 2, 2]
    expected_1 = [0] * 8 + [1] * 6 + [2] * 3
    for t, k1 in enumerate(expected_1):
        x0 = trajectory_0[t] if t < len(trajectory_0) else 0.0
        k0 = expected_0[t] if t < len(expected_0) else 2
        batch = observation([x0, -5.0], g)
        chunk = policy.predict_action_chunk(batch)  # looks, does not advance
        action = policy.select_action(batch)
        torch.testing.assert_close(action, expected_action(policy, plan, batch, [k0, k1]))
        torch.testing.assert_close(chunk[:, 0], action)
    with pytest.raises(ValueError, match="batch size changed"):
        policy.select_action(observation([0.0], g))


def test_closed_loop_with_a_minimum_fraction_holds_each_skill_until_r_max_then_until_its_end_state():
    policy = make_policy(switching="closed_loop", switch_threshold=0.1, switch_timeout=2.0, switch_min_fraction=1.0)
    plan = hand_made_plan(policy)  # r_max 4, 3, 5; end states 1, 2, 3
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(4)
    # env 0 sits at skill 0's end state from step 1 on: it still runs skill 0 for r_max = 4 steps, then
    # switches at once; at skill 1's end state from then on, it runs skill 1 for its r_max = 3 steps.
    # env 1 is at skill 0's end state only from step 6: past r_max, so it holds skill 0 until then; it
    # never reaches skill 1's end state, which times out after 2 x 3 = 6 steps.
    trajectory_0 = [0.0] + [1.0] * 4 + [2.0] * 10
    trajectory_1 = [0.0] * 6 + [1.0] + [0.0] * 8
    expected_0 = [0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2, 2]
    expected_1 = [0] * 6 + [1] * 6 + [2] * 3
    for t in range(len(expected_0)):
        batch = observation([trajectory_0[t], trajectory_1[t]], g)
        torch.testing.assert_close(
            policy.select_action(batch), expected_action(policy, plan, batch, [expected_0[t], expected_1[t]])
        )


@pytest.mark.parametrize("features", ["robot+objects", "robot"])
def test_closed_loop_on_robot_state_only_ignores_the_objects(features):
    policy = make_policy(switching="closed_loop", switch_threshold=0.1, switch_features=features)
    plan = hand_made_plan(policy)
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(3)
    policy.select_action(observation([0.0], g))
    batch = observation([1.0], g)  # the robot at skill 0's end state, the objects far from it
    batch[OBS_ENV_STATE][:, :N_OBJ] = 9.0
    expected = 1 if features == "robot" else 0
    torch.testing.assert_close(policy.select_action(batch), expected_action(policy, plan, batch, [expected]))


def test_effect_switching_ends_a_skill_when_its_object_reaches_its_demo_end_value():
    """The "effect" rule: step 0 ends once object dim 2 has risen to its end value 1.0 (within the tolerance;
    an overshoot counts), step 1 moved no object and runs its fixed r_max = 3, step 2 (dim 5 falling to 3.0)
    is the last and runs on. Env 1's object never rises: step 0 times out after 2 x r_max = 8 steps."""
    policy = make_policy(switching="effect", switch_timeout=2.0, effect_tolerance=0.1)
    plan = hand_made_plan(policy)  # r_max 4, 3, 5
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(6)
    rising = [0.0, 0.5, 0.85, 0.95, 1.4, 0.0, 0.0, 0.0, 0.0, 0.0]  # env 0's dim 2: reaches 0.9+ at step 3
    expected_0 = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2]
    expected_1 = [0] * 8 + [1, 1]
    for t in range(len(rising)):
        batch = observation([0.0, 0.0], g)
        batch[OBS_ENV_STATE][0, 2] = rising[t]
        batch[OBS_ENV_STATE][1, 2] = -1.0
        torch.testing.assert_close(
            policy.select_action(batch), expected_action(policy, plan, batch, [expected_0[t], expected_1[t]])
        )


def test_adaptation_records_the_object_dimension_each_segment_moved_most_start_to_end():
    """effect: +1 / -1 at the object dimension that changed most from the segment's first step to its last,
    none where no object moved (a robot-only change never counts). What moved at the segment's end alone
    does not decide: a switch flicked early, or a kettle's orientation wobbling as it is set down, is smaller
    than the move itself."""
    policy = make_policy(head_conditioning="segment", effect_min_change=0.05)
    obs, action = make_demo(1, 32)
    env = obs[OBS_ENV_STATE].clone()
    env[:, :N_OBJ] = 0.0
    env[4:8, 3] = torch.linspace(0.0, 1.0, 4)  # rises at the end of segment 0 (steps 0..7)
    env[8:, 3] = 1.0
    env[8:10, 6] = -torch.linspace(0.0, 1.0, 2)  # falls early in segment 1 (steps 8..15), then sits still
    env[10:, 6] = -1.0
    env[13:16, 2] = torch.linspace(0.0, 0.3, 3)  # a smaller change, the only one at segment 1's end
    env[16:, 2] = 0.3
    env[20:24, 1] = -torch.linspace(0.0, 0.4, 4)  # falls at the end of segment 2 (16..23)
    env[24:, 1] = -0.4
    state = obs[OBS_STATE].clone()
    state[14:16, 0] = 5.0  # the robot moves at segment 1's end: not an effect
    state[26:30, 1] = 5.0  # segment 3 (24..31) moves the robot alone: no effect
    cuts = torch.zeros(32, dtype=torch.bool)
    cuts[[8, 16, 24]] = True
    plan = adapt(policy, {OBS_STATE: state, OBS_ENV_STATE: env}, action, cuts)
    expected = _effect_rows({0: (DS + 3, 1.0), 1: (DS + 6, -1.0), 2: (DS + 1, -1.0)}, k=4)
    torch.testing.assert_close(plan.effect, expected)


def test_env_progress_switches_the_step_after_the_goal_changes_and_never_on_time():
    """The DIAGNOSTIC rule of the ladder: a change of the goal part is the env crediting a subtask."""
    policy = make_policy(switching="env_progress")
    plan = hand_made_plan(policy)  # r_max 4, 3, 5: the rule must ignore them
    policy.set_plan(plan)
    g = torch.Generator().manual_seed(5)
    goals = torch.randn(3, DE - N_OBJ, generator=g)
    # env 0's goal changes at step 2 and step 9 (long past r_max); env 1's never does.
    goal_index_0 = [0, 0, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2]
    expected_0 = [0, 0, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2]
    for t, k0 in enumerate(expected_0):
        batch = observation([1.0, 2.0], g)  # at skill ends: the closed-loop rule would switch, this one must not
        batch[OBS_ENV_STATE][0, N_OBJ:] = goals[goal_index_0[t]]
        batch[OBS_ENV_STATE][1, N_OBJ:] = goals[0]
        torch.testing.assert_close(policy.select_action(batch), expected_action(policy, plan, batch, [k0, 0]))
    policy.reset()  # a new episode starts at the first skill whatever the goal
    batch = observation([0.0, 0.0], g)
    batch[OBS_ENV_STATE][:, N_OBJ:] = goals[2]
    torch.testing.assert_close(policy.select_action(batch), expected_action(policy, plan, batch, [0, 0]))


def test_switching_config_is_validated():
    for field, value in (
        ("switching", "sometimes"),
        ("switch_threshold", 0.0),
        ("switch_timeout", -1.0),
        ("head_conditioning", "demo"),
        ("switch_features", "goal"),
        ("switch_min_fraction", -0.1),
        ("switch_min_fraction", 1.5),
        ("effect_tolerance", -0.1),
        ("effect_min_change", 0.0),
    ):
        with pytest.raises(ValueError, match=field):
            make_policy(**{field: value})


# --- adapt_checkpoint: a saved trained checkpoint + a tiny LeRobotDataset -------------------------------


@pytest.fixture(scope="module")
def kitchen_like(tmp_path_factory):
    """A 3-episode LeRobotDataset of random kitchen-shaped episodes (12, 40, 3 steps) and a trained-style
    checkpoint (config, weights, processors normalising with the dataset's stats)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_maseil.kitchen.dataset import write_kitchen_dataset
    from lerobot_maseil.kitchen.tasks import KitchenEpisode

    rng = np.random.default_rng(0)
    episodes = [
        KitchenEpisode(
            rng.normal(size=(n, 30)).astype(np.float32),
            rng.uniform(-1, 1, (n, 9)).astype(np.float32),
            ("microwave", "kettle", "light switch", "slide cabinet"),
            "scripted",
        )
        for n in (12, 40, 3)
    ]
    base = tmp_path_factory.mktemp("adapt")
    root = write_kitchen_dataset(episodes, base / "ds", "local/ds")
    meta = LeRobotDataset("local/ds", root=root).meta
    checkpoint = tiny_checkpoint(root, base / "trained", "local/ds")
    return root, checkpoint, meta.stats, episodes


def test_adapt_checkpoint_names_inputs_far_outside_the_training_range(tmp_path, kitchen_like):
    """A new order's goal entry that was constant in training normalises to |goal change| / eps: the adaptation
    warns with the entry's name and records it; demos like the training data give neither."""
    from lerobot_maseil.kitchen.dataset import KITCHEN_FEATURES, write_kitchen_dataset
    from lerobot_maseil.kitchen.tasks import KitchenEpisode, goal_vector

    root, checkpoint, _, episodes = kitchen_like
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*training standard deviations")  # none for training-like demos
        adapt_checkpoint(checkpoint, root, [0, 1], tmp_path / "same")
    assert json.loads((tmp_path / "same" / "adaptation.json").read_text())["inputs_out_of_range"] == {}

    trained_order, new_order = episodes[0].task_order, ("microwave", "kettle", "top burner", "light switch")
    moved = [KitchenEpisode(ep.states, ep.actions, new_order, "scripted") for ep in episodes[:2]]
    new_root = write_kitchen_dataset(moved, tmp_path / "new_order", "local/new_order", progress=False)
    eps = MaseilPolicy.from_pretrained(checkpoint).config.normalization_eps
    jump = np.abs(goal_vector(new_order) - goal_vector(trained_order)) / eps  # the goal was constant: std 0
    names = KITCHEN_FEATURES[OBS_ENV_STATE]["names"]
    n_objects = len(names) - len(jump)
    expected = {names[n_objects + i]: round(float(jump[i]), 1) for i in np.flatnonzero(jump > 10)}
    assert expected  # the top burner's goal entries
    with pytest.warns(UserWarning, match="training standard deviations") as caught:
        adapt_checkpoint(checkpoint, new_root, [0, 1], tmp_path / "new")
    assert all(name in str(caught[0].message) for name in expected)
    record = json.loads((tmp_path / "new" / "adaptation.json").read_text())["inputs_out_of_range"]
    assert record == {OBS_ENV_STATE: pytest.approx(expected, abs=0.11)}


def test_adapt_checkpoint_normalises_adapts_and_writes_a_loadable_checkpoint(tmp_path, kitchen_like, capsys):
    root, checkpoint, stats, episodes = kitchen_like
    out = tmp_path / "adapted"
    main(
        [
            f"--policy.path={checkpoint}",
            f"--dataset.root={root}",
            "--episodes=1,0",
            f"--output_dir={out}",
            "--policy.switching=closed_loop",
        ]
    )
    printed = capsys.readouterr().out
    assert "adaptation wall time:" in printed and f"wrote {out}" in printed
    record = json.loads((out / "adaptation.json").read_text())
    assert record["episodes"] == [1, 0] and record["episode_lengths"] == [40, 12]
    assert record["adaptation_wall_time_s"] > 0 and record["switching"] == "closed_loop"
    assert not list(tmp_path.glob(".adapted.*"))  # no temporary directory left behind
    adapted = MaseilPolicy.from_pretrained(out)
    assert adapted.config.switching == "closed_loop" and adapted.plan is not None

    # the same plan from the raw episodes normalised by hand with the dataset's mean / std
    reference = MaseilPolicy.from_pretrained(checkpoint)

    def norm(key, x):  # in float32 as the processor; observations with the policy's eps, the action LeRobot's
        mean, std = (torch.as_tensor(stats[key][s], dtype=torch.float32) for s in ("mean", "std"))
        eps = 1e-8 if key == ACTION else reference.config.normalization_eps
        return (torch.as_tensor(x, dtype=torch.float32) - mean) / (std + eps)

    from lerobot_maseil.kitchen.dataset import episode_frames

    frames = [episode_frames(ep) for ep in (episodes[1], episodes[0])]
    obs = [{k: norm(k, f[k]).float() for k in (OBS_STATE, OBS_ENV_STATE)} for f in frames]
    acts = [norm(ACTION, f[ACTION]).float() for f in frames]
    plan = adapt(reference, obs, acts)
    assert adapted.plan.skills.tolist() == plan.skills.tolist() == record["plan_skills"]
    for name in SkillPlan.__dataclass_fields__:
        torch.testing.assert_close(getattr(adapted.plan, name), getattr(plan, name), rtol=1e-4, atol=1e-4)

    with pytest.raises(FileExistsError, match="--overwrite"):
        adapt_checkpoint(checkpoint, root, [0], out)
    adapt_checkpoint(checkpoint, root, [0], out, overwrite=True)
    assert json.loads((out / "adaptation.json").read_text())["episodes"] == [0]


def test_adapt_checkpoint_errors(tmp_path, kitchen_like):
    root, checkpoint, _, _ = kitchen_like
    with pytest.raises(ValueError, match=r"\[7\] not in"):
        adapt_checkpoint(checkpoint, root, [0, 7], tmp_path / "a")
    with pytest.raises(ValueError, match=r"\{2: 3\}.*shorter than 4"):
        adapt_checkpoint(checkpoint, root, [0, 2], tmp_path / "a")
    with pytest.raises(ValueError, match="1 to 10"):
        adapt_checkpoint(checkpoint, root, list(range(11)), tmp_path / "a")
    no_weights = tmp_path / "no_weights"
    shutil.copytree(checkpoint, no_weights)
    (no_weights / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="missing model.safetensors"):
        adapt_checkpoint(no_weights, root, [0], tmp_path / "a")
    from lerobot.policies.act.configuration_act import ACTConfig

    act = tmp_path / "act"
    act.mkdir()
    ACTConfig(
        input_features={OBS_STATE: PolicyFeature(FeatureType.STATE, (9,))},
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (9,))},
    )._save_pretrained(act)
    with pytest.raises(ValueError, match="policy type 'act', not 'maseil'"):
        adapt_checkpoint(act, root, [0], tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        adapt_checkpoint(tmp_path / "nowhere", root, [0], tmp_path / "a")
    with pytest.raises(FileNotFoundError, match="not a LeRobotDataset"):
        adapt_checkpoint(checkpoint, tmp_path, [0], tmp_path / "a")
    assert not (tmp_path / "a").exists()


def test_adaptation_can_cut_the_demos_into_a_known_number_of_subtasks(tmp_path, kitchen_like):
    """Segmentation settings are test-time choices: a known number K of subtasks gives a K-step plan."""
    root, checkpoint, _, _ = kitchen_like
    out = tmp_path / "k4"
    main(
        [
            f"--policy.path={checkpoint}",
            f"--dataset.root={root}",
            "--episodes=1",
            f"--output_dir={out}",
            "--policy.segmentation_rule=k_segments",
            "--policy.k_segments=5",
            "--policy.min_segment_length=5",
        ]
    )
    record = json.loads((out / "adaptation.json").read_text())
    assert record["segmentation"]["segmentation_rule"] == "k_segments" and record["segmentation"]["k_segments"] == 5
    assert len(record["plan_skills"]) == 5 and sum(record["plan_r_max"]) == 40
    assert min(record["plan_r_max"]) >= 5
    with pytest.raises(ValueError, match="segmentation_rule"):
        adapt_checkpoint(checkpoint, root, [1], tmp_path / "bad", segmentation_rule="magic")


def test_given_changepoints_replace_the_segmenter():
    """The diagnostic path: cutting at the segmenter's own changepoints gives its plan exactly, and cutting
    at other steps gives those segments (r_max = their lengths, heads conditioned on them)."""
    policy = make_policy(head_conditioning="segment")
    demos = [make_demo(seed, length) for seed, length in ((1, 24), (2, 30))]
    obs, acts = [o for o, _ in demos], [a for _, a in demos]
    own = []
    for o, a in demos:
        flags = torch.zeros(len(a), dtype=torch.bool)
        flags[[s for s, _, _ in reference_segments(policy, o, a)][1:]] = True
        own.append(flags)
    expected, given = adapt(policy, obs, acts), adapt(policy, obs, acts, own)
    for name in SkillPlan.__dataclass_fields__:
        torch.testing.assert_close(getattr(given, name), getattr(expected, name))

    cuts = torch.zeros(24, dtype=torch.bool)
    cuts[[5, 17]] = True
    plan = adapt(policy, obs[0], acts[0], cuts)
    assert plan.r_max.tolist() == [5, 12, 7]
    stats = conditioned(policy, int(plan.skills[1]), [(obs[0], acts[0], 5, 17)])
    torch.testing.assert_close(plan.natural_mean[1], stats.natural_mean, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"changepoints\[0\]: expected a \(24,\) bool"):
        adapt(policy, obs[0], acts[0], cuts[:20])
    with pytest.raises(ValueError, match="one \\(T,\\) bool tensor per demo"):
        adapt(policy, obs, acts, [cuts])


def test_given_skills_replace_pcoc():
    """The labelled-skill diagnostic: each segment takes the given id of its first step, and its head is that
    skill's prior conditioned on the segment; ids out of range or of the wrong length are refused."""
    policy = make_policy(head_conditioning="segment")
    obs, action = make_demo(1, 24)
    cuts = torch.zeros(24, dtype=torch.bool)
    cuts[[8, 16]] = True
    ids = torch.tensor([2] * 8 + [0] * 8 + [2] * 8)
    plan = adapt(policy, obs, action, cuts, ids)
    assert plan.skills.tolist() == [2, 0, 2] and plan.r_max.tolist() == [8, 8, 8]
    stats = conditioned(policy, 0, [(obs, action, 8, 16)])
    torch.testing.assert_close(plan.natural_mean[1], stats.natural_mean, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"skills: expected ids in \[0, n_skills=3\)"):
        adapt(policy, obs, action, cuts, torch.full((24,), 3))
    with pytest.raises(ValueError, match=r"skills\[0\]: expected a \(24,\) int64"):
        adapt(policy, obs, action, cuts, ids[:20])


def chain_rule_evidence(policy: MaseilPolicy, skill: int, obs: dict, action: torch.Tensor, start: int, end: int):
    """log p(a_start..a_end-1 | s, z = skill) as the sum of one-step posterior predictives, each after the
    segment's earlier steps (recursive conjugate updates): the brute-force form of the closed-form evidence."""
    prior = policy.model.primitive_prior().head(skill)
    stats = alpaca.prior_stats(prior)
    with torch.no_grad():
        phi = policy.model.primitive_backbone(torch.cat([obs[OBS_STATE], obs[OBS_ENV_STATE]], -1))
        total = 0.0
        for t in range(start, end):
            total += float(alpaca.log_predictive_prob(stats, prior.noise_var, phi[t], action[t]))
            stats = alpaca.recursive_update(stats, phi[t], action[t])
    return total


def test_exact_skill_assignment_names_each_segment_by_its_evidence_under_every_head():
    """skill_assignment="exact": each segment's skill is the head under which its actions are most likely
    (chain rule over its steps), where PCOC's MAP class can be another (as on this seed)."""
    obs, action = make_demo(1, 24)
    cuts = torch.zeros(24, dtype=torch.bool)
    cuts[[8, 16]] = True
    exact = adapt(make_policy(head_conditioning="segment", skill_assignment="exact"), obs, action, cuts)
    policy = make_policy(head_conditioning="segment")
    by_pcoc = adapt(policy, obs, action, cuts)
    evidence = torch.tensor(
        [[chain_rule_evidence(policy, z, obs, action, a, b) for z in range(3)] for a, b in ((0, 8), (8, 16), (16, 24))]
    )
    assert exact.skills.tolist() == evidence.argmax(-1).tolist()
    assert by_pcoc.skills.tolist() != exact.skills.tolist()
    stats = conditioned(policy, int(exact.skills[1]), [(obs, action, 8, 16)])
    torch.testing.assert_close(exact.natural_mean[1], stats.natural_mean, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="skill_assignment"):
        make_policy(skill_assignment="lstm")


def test_long_segments_become_pieces_that_keep_their_segments_skill():
    """max_plan_step_length: each segment of the reference segmentation is split into near-equal pieces; a
    piece's skill is its whole segment's MAP skill, its r_max its length, its head conditioned on it alone."""
    policy = make_policy(head_conditioning="segment", max_plan_step_length=5)
    obs, action = make_demo(1, 30)
    ref = reference_segments(policy, obs, action)
    pieces = []
    for s, e, z in ref:
        n = -(-(e - s) // 5)
        bounds = [s + -(-i * (e - s) // n) for i in range(n)] + [e]
        pieces += [(a, b, z) for a, b in zip(bounds, bounds[1:])]
    plan = adapt(policy, obs, action)
    assert plan.skills.tolist() == [z for _, _, z in pieces]
    assert plan.r_max.tolist() == [b - a for a, b, _ in pieces] and max(plan.r_max.tolist()) <= 5
    for k, (a, b, z) in enumerate(pieces):
        stats = conditioned(policy, z, [(obs, action, a, b)])
        torch.testing.assert_close(plan.natural_mean[k], stats.natural_mean, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(plan.cov[k], stats.cov, rtol=1e-4, atol=1e-4)
    # pieces that already fit are left alone: the plan is the unsplit one
    unsplit = adapt(make_policy(head_conditioning="segment"), obs, action)
    same = adapt(make_policy(head_conditioning="segment", max_plan_step_length=30), obs, action)
    for name in SkillPlan.__dataclass_fields__:
        torch.testing.assert_close(getattr(same, name), getattr(unsplit, name))
    with pytest.raises(ValueError, match="max_plan_step_length"):
        make_policy(max_plan_step_length=-1)


def test_adapt_checkpoint_can_cut_at_a_dataset_column(tmp_path, kitchen_like):
    """--changepoints_column=subtask_boundary: the plan's segments end where the ground truth credits each
    subtask (an episode built to finish the microwave at frame 30 and the kettle at frame 70)."""
    from lerobot_maseil.kitchen.dataset import write_kitchen_dataset
    from lerobot_maseil.kitchen.tasks import SUBTASK_GOALS, SUBTASK_STATE_INDICES, KitchenEpisode

    _, checkpoint, _, _ = kitchen_like
    rng = np.random.default_rng(1)
    states = rng.normal(0, 0.01, (120, 30)).astype(np.float32)
    for name, frame in (("microwave", 30), ("kettle", 70)):
        states[frame:, list(SUBTASK_STATE_INDICES[name])] = SUBTASK_GOALS[name]
    episode = KitchenEpisode(
        states,
        rng.uniform(-1, 1, (120, 9)).astype(np.float32),
        ("microwave", "kettle", "light switch", "slide cabinet"),
        "scripted",
    )
    root = write_kitchen_dataset([episode], tmp_path / "ds", "local/ds")
    out = tmp_path / "oracle"
    main(
        [
            f"--policy.path={checkpoint}",
            f"--dataset.root={root}",
            "--episodes=0",
            f"--output_dir={out}",
            "--changepoints_column=subtask_boundary",
        ]
    )
    record = json.loads((out / "adaptation.json").read_text())
    assert record["changepoints_column"] == "subtask_boundary"
    assert record["plan_r_max"] == [30, 40, 50]
    with pytest.raises(ValueError, match="no 'nope' column"):
        adapt_checkpoint(checkpoint, root, [0], tmp_path / "bad", changepoints_column="nope")


def test_adapt_overwrite_never_deletes_its_inputs_or_a_folder_it_did_not_write(tmp_path, kitchen_like):
    """--output_dir equal to the dataset, the checkpoint or a parent of either is refused even with --overwrite,
    and so is an existing folder that carries no adapted-checkpoint marker; the inputs are left as they were."""
    root, checkpoint, _, _ = kitchen_like
    before = {p: p.stat().st_mtime_ns for p in (*root.rglob("*"), *checkpoint.rglob("*"))}
    for out in (root, checkpoint, checkpoint.parent, root.parent):
        with pytest.raises(ValueError, match="input --(policy.path|dataset.root)"):
            main(
                [
                    f"--policy.path={checkpoint}",
                    f"--dataset.root={root}",
                    "--episodes=0",
                    f"--output_dir={out}",
                    "--overwrite",
                ]
            )
    assert {p: p.stat().st_mtime_ns for p in (*root.rglob("*"), *checkpoint.rglob("*"))} == before
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "todo.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not written by lerobot-maseil"):
        adapt_checkpoint(checkpoint, root, [0], foreign, overwrite=True)
    assert (foreign / "todo.txt").read_text() == "keep me"


def test_a_plan_refuses_an_environment_of_another_task_unless_asked():
    """The task recorded at adaptation against LeRobot's batch["task"] at an episode's first action."""
    policy = make_policy(adaptation_tasks=["microwave, kettle"])
    policy.set_plan(hand_made_plan(policy))
    g = torch.Generator().manual_seed(0)
    batch = observation([1.0, 3.0], g)
    policy.select_action({**batch, "task": ["microwave, kettle"] * 2})  # the adapted task: runs
    policy.select_action({**batch, "task": ["light switch"] * 2})  # checked once per episode, not every step
    policy.reset()
    with pytest.raises(ValueError, match=r"task \['light switch'\] is not the task this plan was adapted to"):
        policy.select_action({**batch, "task": ["microwave, kettle", "light switch"]})
    policy.reset()
    policy.select_action(batch)  # no task given (a plain Python caller): nothing to compare
    policy.config.allow_task_mismatch = True
    policy.reset()
    with pytest.warns(UserWarning, match="allow_task_mismatch"):
        policy.select_action({**batch, "task": ["light switch"] * 2})


def test_adapt_checkpoint_records_the_demos_task_in_the_checkpoint(tmp_path, kitchen_like):
    root, checkpoint, _, _ = kitchen_like
    adapt_checkpoint(checkpoint, root, [1, 0], tmp_path / "adapted")
    task = "microwave, kettle, light switch, slide cabinet"
    assert MaseilPolicy.from_pretrained(tmp_path / "adapted").config.adaptation_tasks == [task]
    assert json.loads((tmp_path / "adapted" / "adaptation.json").read_text())["tasks"] == [task]


def test_a_truncated_checkpoint_file_or_a_dataset_of_other_shapes_is_named(tmp_path, kitchen_like):
    root, checkpoint, _, episodes = kitchen_like
    for name, match in (
        ("config.json", "config.json is not valid JSON"),
        ("model.safetensors", "model.safetensors is truncated or corrupt"),
    ):
        broken = tmp_path / f"broken_{name}"
        shutil.copytree(checkpoint, broken)
        whole = (broken / name).read_bytes()
        (broken / name).write_bytes(whole[: len(whole) // 2])
        with pytest.raises(ValueError, match=f"{broken}.*{match}"):
            adapt_checkpoint(broken, root, [0], tmp_path / "a")
        with pytest.raises(ValueError, match=match):
            MaseilPolicy.from_pretrained(broken)
    bare = tmp_path / "no_processors"  # LeRobot itself calls this an old checkpoint to migrate
    shutil.copytree(checkpoint, bare)
    for f in bare.glob("policy_*processor*"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match=r"no_processors: no processors \(policy_preprocessor.json"):
        adapt_checkpoint(bare, root, [0], tmp_path / "a")

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    seven = tmp_path / "seven"  # a 7-dim action where the policy was trained on 9
    features = {
        OBS_STATE: {"dtype": "float32", "shape": (9,), "names": None},
        OBS_ENV_STATE: {"dtype": "float32", "shape": (51,), "names": None},
        ACTION: {"dtype": "float32", "shape": (7,), "names": None},
    }
    ds = LeRobotDataset.create(repo_id="local/seven", fps=10, features=features, root=seven, use_videos=False)
    for _ in range(20):
        ds.add_frame(
            {
                OBS_STATE: np.zeros(9, np.float32),
                OBS_ENV_STATE: np.zeros(51, np.float32),
                ACTION: np.zeros(7, np.float32),
                "task": "t",
            }
        )
    ds.save_episode()
    ds.finalize()
    with pytest.raises(ValueError, match=r"feature action has shape \(7,\), the policy was trained on \(9,\)"):
        adapt_checkpoint(checkpoint, seven, [0], tmp_path / "a")
    assert not (tmp_path / "a").exists()
