"""Adapters between gam and the released GAM (the authors' PyTorch code, MIT; the
``GAM`` package, installed from its git repository, not from PyPI: ``UPSTREAM_INSTALL``).

- :class:`GamWorldEnv` (``env.py``): upstream's environment adapter protocol over a gam
  world (``gam serve world``, or any world serving ``sim/reset`` and ``sim/truth``, and
  ``sim/event`` when a trial has events), so that upstream's evaluation loop scores a
  released checkpoint in gam's embedded world, one episode per gam trial::

      python -m GAM.eval.run --env gam_peer.gam_release:GamWorldEnv --ckpt CKPT --config CFG

  ``GamWorldEnv(cfg)`` takes the whole config; ``n_episodes``; ``reset(episode) ->
  instruction``; ``observe() -> {rgb, depth, K, E, state}``; ``step(action) -> (done,
  success)``, one action per step; ``close()``. ``episode`` describes the current one.
- :class:`RunnerSkill` (``skill.py``): gam's skill protocol (``<ns>/skill/<name>``)
  served around upstream's ``GAMRunner`` and ``ActionChunker``, so that ``gam eval
  --external`` drives the released policy as the low-level skill::

      gam-peer serve-skill gam_peer.gam_release:RunnerSkill --set cfg=CFG --set ckpt=CKPT

``conventions.py`` holds what both share (the conversions below, :class:`ActionMapper`,
the lazy import of upstream); ``trials.py`` gam's trial format and :class:`EpisodeCheck`.
Upstream is imported lazily, only by :class:`RunnerSkill` (``GAM.eval.runner``,
``GAM.eval.chunker``; :class:`UpstreamMissingError` says how to install it);
:class:`GamWorldEnv` needs nothing of it (upstream calls it).

**Conventions** (what upstream's runner reads, from gam's messages):

- ``rgb``: (H, W, 3) uint8 RGB, the frame's ``rgb`` as it is.
- ``depth``: (H, W) float32 metres along the camera z axis; unknown pixels (gam: NaN;
  also infinite or not positive) become 0, which upstream reads as missing.
- ``K``: (3, 3) float32 from the frame's intrinsics.
- ``E``: (3, 4) float32 ``[R | t]`` mapping base coordinates to camera coordinates: the
  inverse of gam's ``T_base_camera``, ``[R_bc^T | -R_bc^T t_bc]``. gam's cameras follow
  OpenCV (x right, y down, z forward), as upstream's E does, so no axis change.
- ``state``: (8,) float32, the 7 arm joints (rad, URDF order) then the finger position
  over 0.04 m: gam's ``gripper_width_m`` is the gap between the fingers, each finger at
  half of it, so ``state[7] = gripper_width_m / 2 / 0.04`` (1 open, 0 closed).
- **One action per step**: an action is (8,): the 7 joint targets (absolute, rad) and
  the gripper on the state's scale, mapped back to a width with
  ``gripper_width_m = clip(a[7], 0, 1) * 2 * 0.04`` (within the robot's
  ``gripper_min_width_m`` .. ``gripper_max_width_m``); it must be finite. The env sends
  each action as a one-target ``robot/execute``; the skill sends a chunk's actions as one
  ``robot/execute``. With ``clamp`` (the default) the joints are first clamped into the
  robot's position limits and each step's change to ``velocity_rad_s *
  control_period_s * (1 - 1e-3)`` (a warning tells how many actions were clamped), so
  that the safety filter does not refuse a policy faster than gam's control period.

**GamWorldEnv's config**: the ``gam_peer:`` section of the config upstream passes (an
unknown key, or a value of the wrong type, is an error naming ``gam_peer.<key>``).

==================  ==============================================================
``connect``         endpoint(s) of the world (default ``tcp/127.0.0.1:7447``)
``namespace``       the world's namespace (default ``gam/panda``)
``trials_file``     a JSONL file of trials, as ``gam scenario trials`` prints them;
                    without it the env runs ``gam scenario trials`` with these
                    (which do not go with ``trials_file``):
``scenarios``       scenario file(s) or directories (default: the four paper tasks)
``task``            task name(s) (``--task``, repeated for a list)
``split``           ``id`` or ``ood`` (``--split``; default both)
``trials_id``       ID trials per task (``--trials-id``; default the scenario's)
``trials_ood``      OOD trials per task (``--trials-ood``; default the scenario's)
``seed``            the run seed (``--seed``, as ``gam eval --seed``; default gam's 0)
``gam_bin``         the ``gam`` binary (default ``$GAM_BIN``, else ``gam`` on the PATH)
``step``            a step id (every trial must have it): that step's success decides
                    an episode, and the instruction is that step's operation; default:
                    every step must succeed, and the instruction is the trial's
``max_steps``       an episode's step budget, >= 1 (default: the steps' ``time_limit_s``
                    x ``attempts`` x repetitions / ``control_period_s``)
``clamp``           clamp actions into the limits (default true)
``timeout_s``       how long to wait for the world at start (default 30)
==================  ==============================================================

**An episode** is one trial (episode ``i`` is the ``i``-th). ``reset`` resets the world
to the trial's scene and seed, then performs the trial's ``after_start`` events and,
with ``step``, the ``before_step`` events of that step and of the steps before it (the
episode starts at that step); without ``step``, a ``before_step`` event of a later step
is performed as soon as every step before it is achieved. A step's success criteria are
evaluated through ``sim/truth`` after every action, as gam's evaluator reads them:
``inside`` as PROTOCOL's ``inside``; ``near_start`` as ``near`` the object's position at
the reset (before the events); ``placed_near`` as ``near`` the step's spot (the object
target's referent, or the cup a ``cover_blocks`` event put over it, near a
``start_position`` referent's reset position or a ``free_spot``'s ``position_m``; the
step's tolerance, else 0.05 m); ``uncovered`` as not ``covered``, where a block later in
the trial's ``uncover_order`` uncovered first is a wrong order; ``inside_count`` as at
least ``repeat_max`` (1 when none) of the objects ``inside`` the container. ``success``
is whether all considered steps are achieved now; ``done`` is success, the budget
spent, a wrong order, or an action the world's safety filter refused (logged, in
``episode["error"]``; the episode then fails).

**RunnerSkill**, per goal: ``runner.reset(operation, seed)``, a chunker from the
config's ``eval`` section (``ActionChunker.from_config``); then per chunk, while not
cancelled (checked before every chunk) and within the goal's limits: the world's frame
and state; the prompt points (with a tracker: the tracker's points, its tracks first
reinitialised with the goal's points on the goal's frame, ``keep_seq`` = the goal's
``frame.seq``, so that on the first chunk they are the goal's points and the executor's
reinit is not repeated; without: the goal's points; a target given by a box alone, the
box's centre); one click per slot (``object`` -> slot 0, the pick, ``destination`` ->
slot 1, the place; the role's first visible point, else its first, which a tracker
keeps at its last position); ``runner.act(...)`` with those clicks as the per-frame
extractor's; the chunker's actions until it needs the next query (its ``exec_steps``;
more than 1000 is an error) in one ``robot/execute``; a feedback (the boxes ``act``
returned as the targets' ``box_base``). The skill reports its own outcome from the
gripper (the width against what its commands alone would give at
``gripper_speed_m_s``, 0.2 m/s when ``robot/info`` gives none): a pick-and-place
(PROTOCOL's rule: a placing word or a destination target) succeeds ``settle_chunks``
chunks after it released what it held; a pick-up succeeds when it has held the object
for ``settle_chunks`` chunks after the grasp; the gripper closing to (almost) zero
without holding anything is ``grasp-missed``, losing the object ``dropped``, the goal's
``max_chunks`` / ``max_duration_s`` ``timeout``, a world or tracker error ``internal``.
An error of upstream's (a refused argument, a return of the wrong shape) fails the goal
``internal`` with its message. Its options (``--set KEY=VALUE``, or keywords):
``cfg`` (upstream's config, ``.yaml`` / ``.yml`` read with PyYAML, or ``.json``),
``ckpt``, ``tracker`` (the tracker service ``<ns>/tracker/<name>`` it follows the points
with, default ``segment``: run ``gam serve tracker`` in the namespace, which also
answers ``gam eval``'s reinit; ``none`` keeps the goal's points), ``seed`` (default 0,
plus the goal's index), ``settle_chunks`` (default 2).

**The click hook.** Upstream's runner has no public way to give it 2D targets: its
tracker is private and ``reset`` only clears it. Points are accepted one level down,
by the extractor the runner builds per frame (``PatchTokenExtractor(rgb, depth_m, K, E,
clicks_px, arm_mask, extra_boxes_px, texts)``). :class:`ClickHook` therefore swaps the
runner module's ``PatchTokenExtractor`` for a subclass that replaces ``clicks_px`` with
the goal's points, only while :class:`RunnerSkill`'s own ``runner.act`` call runs, and
the goal fails (``internal``) when that call built no extractor. A cleaner hook upstream
would be a ``clicks`` argument of ``GAMRunner.act`` (or ``GAMRunner.set_points(slot ->
pixels)`` reseeding its tracker); :class:`RunnerSkill` would call that instead.

**Assumptions** about upstream's signatures (its interface facts leave these open; the
tests' stand-in, ``tests/standin/GAM``, is strict about each):

- ``GAM.eval.runner`` has ``GAMRunner`` and refers to ``PatchTokenExtractor`` as a
  module global, building one per frame inside ``act``, with a ``clicks_px`` parameter
  (checked with ``inspect.signature`` when the skill starts); ``clicks_px`` is a list
  with one entry per slot, each ``None`` or an ``(x, y)`` tuple of float pixels;
  ``texts`` are left as the runner passes them.
- ``GAMRunner(cfg, ckpt)`` takes the config dict and the checkpoint as a string;
  ``reset(instruction, seed)`` takes a str and an int; ``act(rgb, depth, K, E, state,
  prefix=None)`` takes the arrays positionally, ``prefix`` by keyword, and returns
  ``(chunk, boxes)``: ``chunk`` float32 (H, Da), ``boxes`` a list of dicts with an int
  ``slot``, ``p`` (3, metres, base frame), ``extents`` (3, full lengths) and ``R`` (9,
  row-major rotation); any other box is an error naming it.
- Slot 0 is the pick, slot 1 the place (as upstream's real-robot agent assigns them);
  the number of slots is ``data.slots``: an int, or the length of a list; absent 2;
  anything else (upstream's ``auto``) is an error asking for the checkpoint's count.
- ``GAM.eval.chunker.ActionChunker.from_config`` takes the ``eval`` section (a mapping);
  ``act(predict)`` calls ``predict`` with one argument, the prefix (None outside RTC;
  :class:`RunnerSkill`'s ``predict`` also accepts none), ``predict`` returns the chunk,
  and ``act`` returns one action, (8,); a new chunker per episode or goal (no reset
  method is used); ``needs_query()`` is true when the next ``act`` queries.
- :class:`RunnerSkill` never calls ``runner.advance``: a chunk runs as one
  ``robot/execute``, so there is no frame between two queries to give it; the clicks
  ``act`` gets each query come from gam's tracker instead of the runner's own.
- ``K``, ``E`` and ``state`` are float32, ``depth`` float32 metres with 0 unknown (never
  NaN); the gripper of a state and an action is the finger position over 0.04 m (the
  Franka hand's finger joint range), so the same scale maps an action back to a width;
  an action's gripper is read as a continuous opening, not thresholded.
- Upstream's evaluation loop (``python -m GAM.eval.run``) takes ``--env MODULE:CLASS``,
  ``--ckpt``, ``--config`` (the yaml it hands the env whole), ``--episodes``,
  ``--max-steps`` and ``--out`` (the directory of ``results.jsonl``); runs
  min(``--episodes``, ``n_episodes``) episodes; calls ``reset(episode)`` with the
  episode's index, seeds ``runner.reset`` with it, calls ``observe`` then ``step`` once
  per action until ``done`` or its max steps, and treats ``step``'s two values as
  booleans (this env returns Python bools).
"""

from __future__ import annotations

from .conventions import (
    ACTION_DIM,
    FINGER_SCALE_M,
    STATE_DIM,
    UPSTREAM_INSTALL,
    ActionMapper,
    UpstreamMismatchError,
    UpstreamMissingError,
    action_array,
    extrinsics_matrix,
    import_upstream,
    intrinsics_matrix,
    observation,
    upstream_depth,
    upstream_state,
)
from .env import ENV_KEYS, EnvConfig, GamWorldEnv
from .skill import (
    SKILL_OPTIONS,
    ClickHook,
    GripperWatch,
    RunnerSkill,
    boxes_by_slot,
    is_pick_and_place,
    load_config,
    n_slots,
)
from .trials import (
    EpisodeCheck,
    InsideCountSuccess,
    NearStartSuccess,
    PlacedNearSuccess,
    Placement,
    Success,
    Trial,
    TrialEvent,
    TrialObject,
    TrialStep,
    UncoveredSuccess,
    gam_scenario_trials,
    parse_trial,
    placement_target,
    read_trials,
)

__all__ = [
    "ACTION_DIM",
    "FINGER_SCALE_M",
    "STATE_DIM",
    "UPSTREAM_INSTALL",
    "UpstreamMissingError",
    "UpstreamMismatchError",
    "import_upstream",
    "intrinsics_matrix",
    "extrinsics_matrix",
    "upstream_depth",
    "upstream_state",
    "observation",
    "action_array",
    "ActionMapper",
    "Success",
    "NearStartSuccess",
    "UncoveredSuccess",
    "InsideCountSuccess",
    "PlacedNearSuccess",
    "TrialObject",
    "TrialStep",
    "TrialEvent",
    "Trial",
    "parse_trial",
    "read_trials",
    "gam_scenario_trials",
    "Placement",
    "placement_target",
    "EpisodeCheck",
    "ENV_KEYS",
    "EnvConfig",
    "GamWorldEnv",
    "SKILL_OPTIONS",
    "ClickHook",
    "GripperWatch",
    "load_config",
    "is_pick_and_place",
    "n_slots",
    "boxes_by_slot",
    "RunnerSkill",
]
