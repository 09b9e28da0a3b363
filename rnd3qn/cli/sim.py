"""`rnd3qn sim`: a picture of a world, or the simulator as a Zenoh node.

rnd3qn sim --render stage2.png --stage 2          top view with robot, rays and goal
rnd3qn sim --realtime [--connect ENDPOINT]        the robot plane, like a real TurtleBot3,
                                                  recorded to runs/sim-<time>/ (--no-record: not)
rnd3qn sim --lockstep --worlds 64                 the training plane: batched step queries
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

from rnd3qn.config import parse
from rnd3qn.core.robots import RobotName
from rnd3qn.core.task import Stage
from rnd3qn.recordings.session import RecordArgs, RecordOptions, recording
from rnd3qn.simulator.faults import SensorFaults
from rnd3qn.wire.keys import validate_name
from rnd3qn.wire.session import SessionArgs, SessionConfig, run_node


@dataclass
class SimConfig:
    """MuJoCo TurtleBot3 worlds: render one, or serve them over Zenoh."""

    stage: Stage = 1
    """Training stage (ignored when --world is given)."""
    world: str | None = None
    """A world instead of a stage: stage1..stage4, a bundled name (corridor, warehouse), a
    YAML file, random:SEED, or a generated training world (generated[:FAMILY]:SEED)."""
    robot: RobotName = "waffle_pi"
    """TurtleBot3 model."""
    render: Path | None = None
    """Write a top-view PNG of the world (robot at the spawn, lidar rays, goal) and exit."""
    realtime: bool = False
    """Serve the robot plane (scan, odom, cmd_vel, goal_pose) on the sim clock at real-time pace."""
    lockstep: bool = False
    """Serve batched step queries for --worlds worlds as fast as the CPU allows."""
    worlds: int = 1
    """Worlds stepped together in lockstep mode."""
    sim_id: str = "0"
    """This sim's id in its keys (<ns>/sim/<id>/...): distinct per sim sharing a namespace."""
    seed: int = 0
    """Seed of goals and lidar noise."""
    threads: int | None = None
    """Physics threads in lockstep mode (default: one per core, at most one per world)."""
    layout_every: int = 0
    """Lockstep mode, generated world: a layout per world, each world moving on to the next
    generated layout at its first reset after this many decisions in it (0: every world keeps
    the first)."""
    layout_stride: int = 1
    """Lockstep mode: the next layout's seed is this much higher (the number of sims, so
    parallel sims never share a layout)."""
    families: tuple[str, ...] = ()
    """Lockstep mode, generated world: the families its layouts cycle through, in order (a
    family named twice gets twice the layouts; default: each of field, corridors, rooms,
    office, movers once)."""
    warmup_families: tuple[str, ...] = ()
    """Lockstep mode, generated world: the families its layouts cycle through first, until it
    has made --warmup-decisions decisions (then --families')."""
    warmup_decisions: int = 0
    """Lockstep mode: decisions (over all its worlds) on --warmup-families before --families."""
    faults: SensorFaults = dataclasses.field(default_factory=SensorFaults)
    """Lockstep mode: lidar faults and action latency (default: none)."""
    dense_lidar: bool = False
    """Lockstep mode: cast the full 360-ray scan a 'min_sector' task pools from (default: the
    24 training rays)."""
    pace: float = 1.0
    """Real-time mode: sim seconds per wall second."""
    cmd_timeout: float = 0.5
    """Real-time mode: stop when no cmd_vel came for this long, s (as the robot's firmware)."""
    width: int = 640
    """Picture width, pixels."""
    height: int = 640
    """Picture height, pixels."""
    zenoh: SessionArgs = dataclasses.field(default_factory=SessionConfig)
    rec: RecordArgs = dataclasses.field(default_factory=RecordOptions)
    """Real-time mode: the run folder and its MCAP recording (`--no-record`, `--run-dir`)."""

    def validate(self) -> None:
        modes = [m for m in ("render", "realtime", "lockstep") if getattr(self, m)]
        if len(modes) != 1:
            raise ValueError("choose exactly one of --render FILE.png, --realtime, --lockstep")
        if self.world is not None:
            self.resolved_world()  # a bad name or file fails here, listing the choices
        if self.worlds < 1:
            raise ValueError(f"--worlds must be >= 1, got {self.worlds}")
        if self.realtime and self.worlds != 1:
            raise ValueError("--realtime runs one world: drop --worlds")
        if not self.pace > 0:
            raise ValueError(f"--pace must be > 0, got {self.pace}")
        if not self.cmd_timeout > 0:
            raise ValueError(f"--cmd-timeout must be > 0 s, got {self.cmd_timeout}")
        validate_name(self.sim_id, "--sim-id")
        self.resolved_world()  # ValueError naming what --world accepts
        if self.layout_every < 0 or self.layout_stride < 1:
            raise ValueError("--layout-every must be >= 0 and --layout-stride >= 1")
        from rnd3qn.simulator.world_generator import check_family_cycle, check_warmup

        check_family_cycle(self.world, self.families, "--families")
        check_warmup(
            self.world,
            self.warmup_families,
            self.warmup_decisions,
            self.layout_every,
            ("--warmup-families", "--warmup-decisions", "--layout-every"),
        )
        self.faults.validate()
        if self.realtime and self.faults.active:
            raise ValueError("--faults.* apply to --lockstep only: drop them")
        self.zenoh.validate()
        if not self.render:  # a picture writes no run folder
            self.rec.validate()

    def resolved_world(self):
        from rnd3qn.simulator.world_generator import world_by_name
        from rnd3qn.simulator.worlds import stage

        return (
            world_by_name(self.world, self.robot) if self.world is not None else stage(self.stage)
        )


def render(cfg: SimConfig) -> int:
    from rnd3qn.simulator.render import render_topdown, save_png

    world = cfg.resolved_world()
    image = render_topdown(
        world,
        cfg.robot,
        goal=world.goals.first,
        width=cfg.width,
        height=cfg.height,
        seed=cfg.seed,
    )
    save_png(cfg.render, image)
    print(f"wrote {cfg.render}")
    return 0


def serve(cfg: SimConfig) -> int:
    from rnd3qn.simulator.batch import BatchWorld, lockstep_batch
    from rnd3qn.simulator.lidar import LidarConfig
    from rnd3qn.simulator.node import LockstepSim, RealtimeSim, describe

    try:
        world = cfg.resolved_world()
    except ValueError as exc:
        print(f"rnd3qn sim: error: {exc}", file=sys.stderr)
        return 2
    info = {
        "stage": cfg.stage if cfg.world is None else None,
        "seed": cfg.seed,
        "mode": "realtime" if cfg.realtime else "lockstep",
    }

    def body(node) -> int:
        if cfg.realtime:
            # 20 Hz odometry ticks; the scan goes out every fourth (5 Hz), 360 beams like LDS-01.
            sim = BatchWorld(
                world,
                cfg.robot,
                1,
                seed=cfg.seed,
                lidar=LidarConfig.lds01(),
                decision_dt=0.05,
                threads=1,
            )
            server = RealtimeSim(
                node, sim, cfg.sim_id, info, cmd_timeout=cfg.cmd_timeout, pace=cfg.pace
            )
            print(
                f"sim {cfg.sim_id}: real time, {describe(world)}, robot {cfg.robot}, "
                f"namespace {node.keys.ns}",
                flush=True,
            )
            with recording(node, cfg.rec.recording_dir("sim"), cfg):
                server.run(node.stop)
        else:
            from rnd3qn.core.task import TaskConfig

            # The rays a task of either pooling learns from (`LidarConfig.for_task`).
            task = TaskConfig(pooling="min_sector" if cfg.dense_lidar else "ray")
            sim = lockstep_batch(
                cfg.world,
                cfg.stage,
                cfg.robot,
                cfg.worlds,
                seed=cfg.seed,
                threads=cfg.threads,
                faults=cfg.faults,
                layout_every=cfg.layout_every,
                layout_stride=cfg.layout_stride,
                families=cfg.families,
                warmup_families=cfg.warmup_families,
                warmup_decisions=cfg.warmup_decisions,
                lidar=LidarConfig.for_task(task),
            )
            LockstepSim(node, sim, cfg.sim_id, info)
            print(
                f"sim {cfg.sim_id}: lockstep, {cfg.worlds} worlds, world 0 {describe(sim.world)}, "
                f"robot {cfg.robot}, namespace {node.keys.ns}",
                flush=True,
            )
            node.stop.wait()
        if node.drops.total:
            print(f"sim {cfg.sim_id}: {node.drops}", file=sys.stderr)
        if sim.physics_resets:
            print(
                f"sim {cfg.sim_id}: {sim.physics_resets} unstable-physics resets", file=sys.stderr
            )
        return 0

    return run_node(cfg.zenoh, "sim", cfg.sim_id, body)


def main(argv: list[str]) -> int:
    cfg = parse(SimConfig, argv, "rnd3qn sim", __doc__)
    return render(cfg) if cfg.render is not None else serve(cfg)
