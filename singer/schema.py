"""The schema of singer's composed config (conf/): one dataclass per config group.

`pipeline.yaml` names `singer.schema:Config`; the engine checks every composed config against
it (`singer.pipeline.schema.validate_config`) before any stage runs, so a typo or an
out-of-range override exits 2 naming the key instead of failing minutes into a run. Bounds are
`field(metadata=...)` with ge/gt/le/lt. This module is plain dataclasses and imports nothing
heavy: a no-op `singer run` imports it (each class has a docstring, which also spares
`dataclass` an `inspect.signature` call per class at import).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

HeatmapBackend = Literal["similarity", "learned", "clipseg"]  # singer.perception.backend.BACKENDS
Precision = Literal["auto", "fp32", "bf16"]  # singer.precision.PRECISIONS
BuiltinProtocol = Literal["paper_text", "reference"]  # singer.learn.protocols.BUILTIN


def _ge(bound):
    return field(metadata={"ge": bound})


def _gt(bound):
    return field(metadata={"gt": bound})


def _fraction():
    return field(metadata={"ge": 0.0, "le": 1.0})


def _split_fraction():
    # split_branches needs at least one training branch: [0, 1).
    return field(metadata={"ge": 0.0, "lt": 1.0})


@dataclass
class Engine:
    """`engine`: how the pipeline engine keys stages."""

    strict_env: bool  # third-party package versions a stage imports enter its cache key
    jobs: int = _ge(1)  # stages run at once (independent ones, each in a child process); not in any key
    skip: list[str] = field(default_factory=list)  # stages left out of the run, and what needs them (not in any key)


@dataclass
class StoreConfig:
    """`store`: the shared remote cache (singer.store.remote; docs/cluster.md). Not in any key."""

    remote: str | None = field()  # s3://BUCKET/PREFIX; null: the local store only
    endpoint: str | None = field()  # an S3-compatible server's URL (null: AWS_ENDPOINT_URL or AWS)
    profile: str | None = field()  # a profile of ~/.aws/config (null: the environment's credentials)
    region: str | None = field()
    fetch: bool = field()  # read-through: a stage with a complete remote record is downloaded, not computed
    push: Literal["off", "on_success"] = field()  # write-through after each stage that ran
    timeout_s: float = field(default=5.0, metadata={"gt": 0.0})  # connect timeout of each request


@dataclass
class Collision:
    """`collision`: the distance field built from the scene's Gaussians."""

    voxel_m: float = _gt(0.0)
    opacity_min: float = _fraction()
    outlier_neighbors: int = _ge(1)
    outlier_sigma: float = _gt(0.0)


@dataclass
class Sim:
    """`sim`: episode physics, noise and termination."""

    collision_radius_m: float = _ge(0.0)
    success_distance_m: float = _gt(0.0)
    sensor_noise_std: float = _ge(0.0)
    model_noise_std: float = _ge(0.0)
    max_time_s: float = _gt(0.0)


@dataclass
class Rollout:
    """`rollout`: how closed-loop policy flights are batched (dagger, failures, evaluate)."""

    # Drones flown in lockstep per ctx.map item. Batches are cut from the jobs sorted by
    # identity, so this value (not the worker count) decides which episodes share a batch.
    batch_size: int = _ge(1)
    eval_batch_size: int = _ge(1)  # the same for the evaluate stage, which flies many more
    runtime: Literal["torch", "onnx"] = field()  # the networks' engine in a flight: singer.learn.world.RUNTIMES


@dataclass
class Camera:
    """`camera`: render resolutions (policy input, MCAP logging)."""

    # The policy's input: SqueezeNet needs >= 17 px (singer.policy.squeezenet.MIN_INPUT_SIZE).
    width: int = _ge(17)
    height: int = _ge(17)
    mcap_width: int = _ge(8)
    mcap_height: int = _ge(8)


@dataclass
class Mpc:
    """`expert.mpc`: the MPC expert's horizon and solver."""

    horizon: int = _ge(1)
    solver: Literal["sqpmethod", "ipopt", "fatrop"] = field()  # singer.expert.mpc.SOLVERS


@dataclass
class Expert:
    """`expert`: RRT* branches, their time parameterisation and the expert flights."""

    nbranches: int = _ge(1)
    altitude_band_m: tuple[float, float] = _ge(0.0)  # (low, high) above the floor
    clearance_m: float = _ge(0.0)
    merge_distance_m: float = _ge(0.0)
    edge_resolution_m: float = _gt(0.0)
    rrt_iterations: int = _ge(1)
    min_reference_clearance_m: float = _ge(0.0)
    speed_mps: float = _gt(0.0)
    hover_s: float = _ge(0.0)
    unseen_per_object: int = _ge(0)  # 0: no unseen launches
    mcap_every: int = _ge(1)
    batch: int = _ge(1)
    mpc: Mpc = field()


@dataclass
class Augment:
    """`augment`: perturbed re-flights of every expert branch."""

    reps: int = _ge(1)  # rollouts per branch; 0 would leave BC no samples
    pos_m: float = _ge(0.0)  # half-widths of the uniform start perturbations
    vel_mps: float = _ge(0.0)
    quat: float = _ge(0.0)
    mass_frac: float = field(metadata={"ge": 0.0, "lt": 1.0})  # factor 1 +- frac must stay positive
    thrust_frac: float = field(metadata={"ge": 0.0, "lt": 1.0})
    batch: int = _ge(1)


@dataclass
class Policy:
    """`policy`: what the SV-Net policy sees."""

    image_kind: Literal["heatmap", "rgb"] = field()  # singer.policy.svnet.IMAGE_KINDS
    centroid: bool = field()
    arrival: bool = field()  # an arrival output (declared arrival)


@dataclass
class Search:
    """`verify.search`: the expert's convention while the target is out of view."""

    yaw_rate_rps: float = field(metadata={"gt": 0.0, "le": 5.0})  # singer.sim.frames.RATE_BOUND
    direction: Literal[1, -1] = field()
    confirm_frames: int = _ge(1)


@dataclass
class Verify:
    """`verify`: search, declared arrival and the regimes that test them (dagger@verify)."""

    search: Search = field()
    demos_per_object: int = _ge(1)
    absent_demos_per_query: int = _ge(0)
    absent_demo_turns: float = field(metadata={"gt": 0.0})
    arrival_weight: float = _ge(0.0)
    threshold: float = field(metadata={"gt": 0.0, "lt": 1.0})
    consecutive: int = _ge(1)
    search_rollouts_per_round: int = _ge(0)
    search_per_object: int = _ge(0)
    distractor_per_object: int = _ge(0)
    absent_per_query: int = _ge(0)


@dataclass
class BC:
    """`bc`: behavioral cloning."""

    epochs: int = _ge(1)
    history_epochs: int = _ge(1)
    lr: float = _gt(0.0)
    batch_size: int = _ge(1)
    val_fraction: float = _split_fraction()
    precision: Precision = field()  # auto: bf16 autocast + channels_last where the CPU has bf16


@dataclass
class Dagger:
    """`dagger`: DAgger rounds with best-round rollback."""

    rounds: int = _ge(0)  # 0: round 0 (the BC policy) only
    epochs: int = _ge(1)
    lr: float = _gt(0.0)
    rollouts_per_round: int = _ge(1)
    val_rollouts: int = _ge(1)
    beta: float = _fraction()  # a probability (the first round's, under a decaying schedule)
    beta_schedule: Literal["off", "constant", "exponential", "linear"] = field()  # dagger.BETA_SCHEDULES
    beta_decay: float = _fraction()  # per round, exponential schedule
    annotate: Literal["all", "deviation"] = field()  # singer.learn.dagger.ANNOTATE_RULES
    annotate_deviation_m: float = _ge(0.0)
    annotate_deviation_deg: float = _ge(0.0)
    annotate_near_goal_m: float = _ge(0.0)
    validation: Literal["disjoint", "test_subset"] = field()  # the rollback's starts
    protocol: BuiltinProtocol = field()  # how validation flights are judged
    patience: int | None = field(metadata={"ge": 1})  # stop after this many rounds without a new best
    precision: Precision = field()


@dataclass
class Failures:
    """`failures`: the hard branches kept for offline RL."""

    max_hard: int = _ge(1)  # IQL's offline data comes from these branches
    protocol: BuiltinProtocol = field()  # what counts as a failure, and where an episode ends


@dataclass
class IQL:
    """`iql`: offline implicit Q-learning on the failures."""

    mode: Literal["full", "head"] = field()  # singer.learn.iql.IQL_MODES
    steps_full: int = _ge(1)
    steps_head: int = _ge(1)
    expectile: float = field(metadata={"gt": 0.0, "lt": 1.0})  # as IQLConfig checks
    temperature: float = _ge(0.0)
    gamma: float = _fraction()
    tau: float = field(metadata={"gt": 0.0, "le": 1.0})
    batch_size: int = _ge(1)
    lr: float = _gt(0.0)


@dataclass
class Protocol:
    """`evaluate.protocol[i]` written out: how a flight is judged (singer.learn.protocols)."""

    name: str = field()  # names its columns (success@NAME): a letter, then letters, digits or _
    horizon: Literal["paper_text", "reference"] = field()  # singer.learn.protocols.HORIZONS
    success: Literal["final_state", "first_entry"] = field()  # SUCCESS_RULES
    collision: Literal["any", "before_success"] = field()  # COLLISION_RULES
    fov: Literal["in_view", "yaw", "none"] = field()  # FOV_RULES
    radius: Literal["success_distance", "goal_radius"] = field()  # RADII
    radius_plus_m: float = field(default=0.0, metadata={"ge": 0.0})
    settle: bool = False  # the window ends at the flight's own settle at the goal
    yaw_limit_deg: float = field(default=42.5, metadata={"gt": 0.0, "le": 180.0})  # half field of view, fov: yaw
    desc: str = ""


@dataclass
class Evaluate:
    """`evaluate`: the evaluation protocol."""

    queries: list[str] | None = field()  # null: every target of the scene
    seen_per_object: int = _ge(1)
    unseen_per_object: int = _ge(0)
    mcap_episodes: int = _ge(0)
    oracle_backend: HeatmapBackend = field()
    hard_heldout_per_branch: int = _ge(0)  # fresh starts per hard branch (0: no held-out hard regime)
    # How the evaluate stage judges every flight: built-in names or mappings; the first is the
    # report's headline. Read after the flights, so no flight depends on it.
    protocol: list[BuiltinProtocol | Protocol] = field()
    seen_start: Literal["perturbed", "exact"] = field()  # singer.learn.evaluation.SEEN_STARTS
    seen_branches: int | None = field(default=None, metadata={"ge": 1})  # seen starts from each target's first N branches


@dataclass
class Report:
    """`report`: the report's figures."""

    examples: int = _ge(1)


@dataclass
class Executor:
    """`executor` (group: local | ray): where `ctx.map` runs."""

    kind: Literal["local", "ray"] = field()
    workers: int | None = _ge(1)  # null: the number of CPUs
    address: str | None = None  # ray only (executor/local.yaml has no such key)


@dataclass
class RoomFamily:
    """`scene.family` (scene=family): room `index` of the generated family `seed` (singer.sim.family)."""

    seed: int = _ge(0)
    index: int = _ge(0)
    size_m: list[list[float]] = field()  # [min, max] of the room's x, y and z, m
    obstacles: list[int] = field()  # [min, max] obstacles besides the table (ladders, shelves, pillars)
    light: list[float] = field()  # [min, max] of the factor on every colour
    max_draws: int = _ge(1)  # draws tried before a room index is reported impossible (exit 2)


@dataclass
class Scene:
    """`scene` (group: room | ply | family): the procedural room, a user's 3DGS PLY, or a room
    of a generated family."""

    kind: Literal["room", "ply", "family"] = field()
    path: str | None = field()  # the PLY (scene=ply); "???" until set, which the scene stage reports
    yaml: str | None = field()
    seed: int = _ge(0)  # numpy seeds are non-negative
    density: float = _gt(0.0)
    labels: str | None = None  # scene=ply: per-Gaussian labels (.npy) for a PLY without a `label` property
    family: RoomFamily | None = None  # scene=family only


@dataclass
class Clipseg:
    """`perception.clipseg`: the CLIPSeg backend."""

    path: str | None = field()
    batch_size: int = _ge(1)


@dataclass
class PerceptionTrain:
    """`perception.train`: the in-pipeline segmenter's training."""

    frames: int = _ge(1)
    epochs: int = _ge(1)
    batch_size: int = _ge(1)
    lr: float = _gt(0.0)
    val_fraction: float = _split_fraction()
    precision: Precision = field()


@dataclass
class Perception:
    """`perception` (group: learned | similarity | clipseg): the heatmap backends."""

    backend: HeatmapBackend = field()  # heatmaps the policy trains on
    eval_backend: HeatmapBackend = field()  # heatmaps at deployment
    clipseg: Clipseg = field()
    train: PerceptionTrain = field()


@dataclass
class Config:
    """The whole composed config (conf/config.yaml plus its groups and profile)."""

    seed: int = _ge(0)
    torch_threads: int = _ge(1)  # torch threads of the training stages (in their keys: float sums split by thread)
    profile_name: str = field()
    engine: Engine = field()
    store: StoreConfig = field()
    collision: Collision = field()
    sim: Sim = field()
    rollout: Rollout = field()
    camera: Camera = field()
    expert: Expert = field()
    augment: Augment = field()
    policy: Policy = field()
    verify: Verify = field()
    bc: BC = field()
    dagger: Dagger = field()
    failures: Failures = field()
    iql: IQL = field()
    evaluate: Evaluate = field()
    report: Report = field()
    executor: Executor = field()
    scene: Scene = field()
    perception: Perception = field()

    @staticmethod
    def cross_checks(data: dict) -> list[str]:
        """Rules across keys (see `singer.pipeline.schema.validate_config`), so that these
        mistakes exit 2 before the first stage instead of when the stage that reads them runs."""
        problems = []
        perception = data["perception"]
        if "clipseg" in (perception["backend"], perception["eval_backend"]) and not perception["clipseg"]["path"]:
            problems.append("perception.clipseg.path = null: the clipseg backend needs a local CLIPSeg model "
                            "directory (perception.clipseg.path=DIR)")
        low, high = data["expert"]["altitude_band_m"]
        if low > high:
            problems.append(f"expert.altitude_band_m = [{low}, {high}]: expected low <= high")
        problems += _protocol_problems(data["evaluate"]["protocol"])
        queries = [str(q) for q in data["evaluate"].get("queries") or []]
        known = _scene_queries(data["scene"]) if queries else None
        if known is not None:
            problems += [f"evaluate.queries: unknown query {q!r}; this scene's targets are "
                         + ", ".join(repr(k) for k in known) for q in queries if q not in known]
        return problems


def _protocol_problems(protocols: list) -> list[str]:
    """Names that cannot name a protocol's columns, or name two protocols."""
    import re

    if not protocols:
        return ["evaluate.protocol = []: expected at least one protocol (paper_text, reference or a mapping)"]
    problems, names = [], []
    for i, item in enumerate(protocols):
        name = item if isinstance(item, str) else item["name"]
        if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", name):
            problems.append(f"evaluate.protocol[{i}].name = {name!r}: expected a letter, then letters, digits or _ "
                            "(it names the columns success@NAME)")
        if name in names:
            problems.append(f"evaluate.protocol[{i}]: the name {name!r} is taken by evaluate.protocol"
                            f"[{names.index(name)}]; each protocol names its own columns")
        names.append(name)
    return problems


def _scene_queries(scene: dict) -> list[str] | None:
    """The target queries of the configured scene, or None when they cannot be read up front
    (the scene stage then reports the scene's own problem)."""
    if scene["kind"] in ("room", "family"):  # a family room has the embedded room's targets
        from singer.sim.room import TARGET_RADII

        return list(TARGET_RADII)
    path = scene.get("yaml")
    if not path or path == "???":
        return None
    try:
        import yaml

        with open(path) as handle:
            meta = yaml.safe_load(handle)
        return [str(t["query"]) for t in meta["targets"]]
    except Exception:  # unreadable or malformed: the scene stage names the problem
        return None
