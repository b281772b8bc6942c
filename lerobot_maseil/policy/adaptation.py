"""Few-shot adaptation: 1-10 demos of a new task -> a `SkillPlan`, by conjugate updates, no gradient step."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from lerobot_maseil.bayes import alpaca, segmentation
from lerobot_maseil.policy import estep
from lerobot_maseil.policy.configuration_maseil import MAX_ADAPT_DEMOS
from lerobot_maseil.policy.observations import environment_state
from lerobot_maseil.policy.plan import SkillPlan

if TYPE_CHECKING:  # for annotations only: modeling_maseil does not import this module
    from lerobot_maseil.policy.modeling_maseil import Maseil, MaseilPolicy

Demo = dict[str, Tensor]


def demo_batch(
    observations: Demo | list[Demo], actions: Tensor | list[Tensor]
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pad 1-10 demos into (state (B, T, ds), env_state (B, T, de), action (B, T, da), mask (B, T))."""
    if isinstance(actions, Tensor):
        observations, actions = [observations], [actions]
    if not 1 <= len(actions) <= MAX_ADAPT_DEMOS or len(observations) != len(actions):
        raise ValueError(
            f"demos: expected 1 to {MAX_ADAPT_DEMOS} demos with as many observation dicts, got "
            f"{len(actions)} actions and {len(observations)} observations"
        )
    lengths = [len(a) for a in actions]
    for i, (obs, a) in enumerate(zip(observations, actions)):
        if a.ndim != 2 or len(a) < 1 or any(v.shape[0] != len(a) for v in (obs[OBS_STATE], environment_state(obs))):
            raise ValueError(
                f"demo {i}: expected (T, d) tensors of one length T >= 1 for state, environment state and action"
            )
    longest = max(lengths)

    def pad(x: Tensor) -> Tensor:
        return torch.cat([x, x.new_zeros(longest - len(x), *x.shape[1:])])

    state = torch.stack([pad(o[OBS_STATE]) for o in observations])
    env_state = torch.stack([pad(environment_state(o)) for o in observations])
    action = torch.stack([pad(a) for a in actions])
    mask = torch.arange(longest, device=action.device)[None] < torch.tensor(lengths, device=action.device)[:, None]
    return state, env_state, action, mask


def _aligned_plan_step(model: Maseil, state: Tensor, env_state: Tensor, mask: Tensor, plan_starts: Tensor) -> Tensor:
    """Plan step of every demo step, (B, T) long (-1 past each demo's end): demo b is aligned onto demo 0 by
    DTW on the normalised robot + object state, and takes the step of demo 0's segment it is aligned with."""
    features = model.select_features("robot+objects", state, env_state)  # (B, T, ds + n_obj)
    lengths = mask.sum(-1)
    match = segmentation.align_to_reference(features[0, : int(lengths[0])], features, lengths)  # (B, T)
    step_of_reference = torch.bucketize(match.clamp(min=0), plan_starts, right=True) - 1
    return torch.where(match >= 0, step_of_reference, torch.full_like(match, -1))


def _given_per_step(name: str, values: Tensor | list[Tensor], mask: Tensor, dtype: torch.dtype) -> Tensor:
    """Pad 1-10 per-demo per-step values (T_i,) of `dtype` into (B, T) like `demo_batch`, checking lengths."""
    per_demo = [values] if isinstance(values, Tensor) else list(values)
    lengths = mask.sum(-1).tolist()
    kind = str(dtype).removeprefix("torch.")
    if len(per_demo) != len(lengths):
        raise ValueError(f"{name}: expected one (T,) {kind} tensor per demo ({len(lengths)}), got {len(per_demo)}")
    out = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    for i, (f, n) in enumerate(zip(per_demo, lengths, strict=True)):
        if f.dtype != dtype or f.shape != (n,):
            raise ValueError(
                f"{name}[{i}]: expected a ({n},) {kind} tensor (demo {i}'s length), got {tuple(f.shape)} {f.dtype}"
            )
        out[i, :n] = f.to(mask.device)
    return out


def _effect(change: Tensor, min_change: float) -> Tensor:
    """+1 / -1 at the dimension of largest |change| of each plan step (K, D), 0 elsewhere and where none reaches
    `min_change`: the "effect" switching rule's dimension and direction."""
    size, where = change.abs().max(-1)  # (K,) each
    effect = torch.zeros_like(change)
    effect[torch.arange(change.shape[0], device=change.device), where] = change.gather(1, where[:, None])[:, 0].sign()
    return torch.where((size >= min_change)[:, None], effect, torch.zeros_like(effect))


def _plan_demos(per_demo: Tensor, rule: str, aligned: bool) -> Tensor:
    """(B,) bool: the demos whose segments make the plan, from their segment counts per_demo (B,). All of them
    when the counts agree (under "aligned", which warps every demo onto the first, the first alone); when they
    differ, the first demo alone (rule "first") or the demos of the most common count, ties going to the
    count of the earliest of them (rule "modal"), so that more demos shape the plan."""
    first = torch.arange(per_demo.shape[0], device=per_demo.device) == 0
    if aligned:
        return first
    if bool((per_demo == per_demo[0]).all()):
        return torch.ones_like(first)
    if rule == "first":
        return first
    values, freq = per_demo.unique(return_counts=True)
    modal = torch.isin(per_demo, values[freq == freq.max()])  # (B,) demos of a most common count
    return per_demo == per_demo[modal][0]


@torch.no_grad()
def adapt(
    policy: MaseilPolicy,
    observations: Demo | list[Demo],
    actions: Tensor | list[Tensor],
    changepoints: Tensor | list[Tensor] | None = None,
    skills: Tensor | list[Tensor] | None = None,
) -> SkillPlan:
    """Few-shot adaptation to 1-10 demos, in the policy's normalised space (the preprocessor's output).

    observations: {observation.state: (T, ds), observation.environment_state: (T, de)} and actions (T, da),
    or lists of those (one per demo, any lengths). All demos are segmented in one padded batch (E-step and
    the configured rule), every segment is classified (MAP skill: PCOC's, or with skill_assignment="exact" the
    heads' exact posterior) and, with `max_plan_step_length`,
    split into pieces of at most that length that keep its skill (each piece is then a "segment" below). The plan: when all demos have the
    same number K of segments, step k's skill is the majority over the demos of their k-th skill (ties: the
    first demo's), r_max_k the rounded mean of their k-th segment lengths and the end state the mean of their
    k-th end states; otherwise the same over the demos `config.plan_demos` picks (the first alone, or those of
    the most common segment count). With `head_conditioning="aligned"` the plan is always
    the first demo's segments, every other demo is time-warped onto the first (DTW on the normalised robot +
    object state) and its steps go to the plan step they are aligned with; r_max_k is the rounded mean over
    the demos of the steps aligned with step k. Each step's head is the prior of its skill conditioned by one
    conjugate update Lambda = Lambda0 + Phi^T Phi, Q = Q0 + Phi^T A over the demo steps
    `config.head_conditioning` assigns to it (none under "prior": the skill's prior itself).

    changepoints: (T,) bool per demo (True where a segment starts) to cut the demos with instead of the
    segmenter; a diagnostic (e.g. the kitchen's ground-truth subtask boundaries, to measure what segmentation
    costs), not the few-shot method, which never sees labels.
    skills: (T,) long per demo in [0, n_skills): each segment takes the skill of its first step instead of
    PCOC's MAP class; the same kind of diagnostic (the kitchen's labelled subtask ids, for heads trained on
    them by experiments/labelled_training.py).
    """
    model, cfg = policy.model, policy.config
    policy.eval()
    state, env_state, action, mask = demo_batch(observations, actions)
    n_demos = state.shape[0]
    if changepoints is None:
        changepoints = estep.e_step(model, state, env_state, action, mask).changepoints
    else:
        changepoints = _given_per_step("changepoints", changepoints, mask, torch.bool)
    segments, seg_phi, seg_action, hier = model.gather(state, env_state, action, changepoints, mask)
    if skills is None:
        skills = model.map_skills(cfg.skill_assignment, segments, seg_phi, seg_action, hier)  # (S,)
    else:
        per_step = _given_per_step("skills", skills, mask, torch.long)  # (B, T)
        if bool(((per_step < 0) | (per_step >= cfg.n_skills))[mask].any()):
            raise ValueError(f"skills: expected ids in [0, n_skills={cfg.n_skills})")
        skills = per_step[segments.window, segments.start]  # (S,)
    if cfg.max_plan_step_length:
        # Pieces of bounded length, each of its whole segment's skill: segments and pieces are both ordered
        # by (demo, start), so a piece's segment is the last one starting at or before it.
        horizon = mask.shape[1]
        segment_key = segments.window * horizon + segments.start  # (S,)
        changepoints = segmentation.split_long_segments(changepoints, cfg.max_plan_step_length, mask)
        segments, seg_phi, seg_action, hier = model.gather(state, env_state, action, changepoints, mask)
        parent = torch.searchsorted(segment_key, segments.window * horizon + segments.start, right=True) - 1
        skills = skills[parent]
    n_segments = skills.shape[0]
    end_state = hier.values_at(hier.last_step)[:, : cfg.switch_state_dim]  # (S, ds + n_obj)
    # What each segment did to the objects, start to end: with the effect rule a segment ends where its
    # object stops, and its last quarter can be the placing of a kettle (its quaternion wobbles, while the
    # move is in x and y) or the idle tail after a flicked switch (sensor noise).
    object_change = hier.change()[:, : cfg.switch_state_dim]  # (S, ds + n_obj)
    object_change[:, : state.shape[-1]] = 0  # a robot motion is never an effect

    # Segments are ordered by demo, then by time: position of each within its demo.
    per_demo = torch.bincount(segments.window, minlength=n_demos)  # (B,)
    first = per_demo.cumsum(0) - per_demo
    position = torch.arange(n_segments, device=skills.device) - first[segments.window]  # (S,)
    planned = _plan_demos(per_demo, cfg.plan_demos, aligned=cfg.head_conditioning == "aligned")  # (B,)
    planned_segments = planned[segments.window]  # (S,)
    n_steps, n_planned = int(per_demo[planned][0]), int(planned.sum())
    by_demo = skills[planned_segments].view(n_planned, n_steps)  # (B', K) of the planned demos
    votes = nn.functional.one_hot(by_demo, cfg.n_skills).sum(0)  # (K, N)
    first_votes = votes.gather(1, by_demo[:1].T)[:, 0]  # votes for the first planned demo's skill, (K,)
    plan_skills = torch.where(first_votes == votes.max(-1).values, by_demo[0], votes.argmax(-1))
    r_max = segments.lengths[planned_segments].view(n_planned, n_steps).to(end_state.dtype).mean(0).round().long()
    plan_end = end_state[planned_segments].view(n_planned, n_steps, -1).mean(0)
    plan_change = object_change[planned_segments].view(n_planned, n_steps, -1).mean(0)
    step_of_segment = torch.where(planned_segments, position, torch.full_like(position, -1))

    # Which demo steps condition the head of each plan step, (K, n_points).
    point_segment, point_offset = torch.nonzero(segments.mask).unbind(-1)  # (n_points,) each
    phi, y = seg_phi[segments.mask], seg_action[segments.mask]  # every real demo step once, (n_points, ...)
    steps_k = torch.arange(n_steps, device=skills.device)
    if cfg.head_conditioning == "aligned":
        point_demo = segments.window[point_segment]
        point_time = segments.start[point_segment] + point_offset
        point_step = _aligned_plan_step(model, state, env_state, mask, segments.start[:n_steps])[point_demo, point_time]
        point_mask = point_step[None, :] == steps_k[:, None]
        aligned = torch.zeros(n_demos, n_steps, device=skills.device).index_put_(
            (point_demo, point_step), torch.ones(()), accumulate=True
        )
        r_max = aligned.mean(0).round().long().clamp(min=1)
    else:
        if cfg.head_conditioning == "skill":
            uses = skills[None, :] == plan_skills[:, None]  # (K, S)
        elif cfg.head_conditioning == "prior":
            uses = torch.zeros(n_steps, n_segments, dtype=torch.bool, device=skills.device)
        else:
            uses = step_of_segment[None, :] == steps_k[:, None]
        point_mask = uses[:, point_segment]
    heads = model.primitive_prior().head(plan_skills)  # the prior of each step's skill, (K, ...)
    # A tempered posterior: scaling a point by T^-1/2 scales its Phi^T Phi and Phi^T Y terms by 1/T.
    weight = cfg.adaptation_temperature**-0.5
    phi, y = phi * weight, y * weight
    stats = alpaca.batch_posterior(heads, phi.expand(n_steps, *phi.shape), y.expand(n_steps, *y.shape), point_mask)
    effect = _effect(plan_change, cfg.effect_min_change)
    fields = (plan_skills, stats.cov, stats.natural_mean, heads.noise_var, r_max, plan_end, effect)
    plan = SkillPlan(*(x.detach().clone().contiguous() for x in fields))  # own storage each: safetensors-safe
    policy.set_plan(plan)
    return plan
