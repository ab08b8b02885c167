"""Render a benchmark run as Markdown (``BENCHMARKS.md``).

Every number in the tables comes from the results passed in; the only hand-written part is
the profile section, read from ``benchmarks/PROFILE.md`` and appended verbatim.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

PROFILE_NOTES = Path(__file__).with_name("PROFILE.md")


def _int(x: float) -> str:
    return f"{x:,.0f}"


def _us(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def _ratio(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}x"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    align = [":---"] + ["---:"] * (len(header) - 1)
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _machine(results: dict[str, Any]) -> list[str]:
    machine = results["machine"]
    packages = ", ".join(f"{name} {version}" for name, version in machine["packages"].items())
    load = results.get("load_after") or []
    return [
        "## Machine",
        "",
        f"- CPU: {machine['cpu']}, {machine['cores']} cores ({machine['os']})",
        f"- Python {machine['python']}; {packages}",
        f"- Load average (1/5/15 min) before the run: {', '.join(map(str, machine['load']))}; "
        f"after: {', '.join(map(str, load))}",
        f"- Command: `{results['command']}` (started {results['started']}, took {results['seconds']:.0f} s)",
        "",
    ]


def _targets(results: dict[str, Any]) -> list[str]:
    rows = []
    for target in results["targets"]:
        verdict = {True: "met", False: "**missed**", None: "not measured"}[target["met"]]
        rows.append([target["name"], target["goal"], _ratio(target["value"]), verdict])
    return ["## Targets", "", *_table(["target", "goal", "measured", ""], rows), ""]


def _sim(rows: list[dict[str, Any]]) -> list[str]:
    body = [
        [f"{r.get('size', 9)}x{r.get('size', 9)}", str(r["obstacles"]), str(r["num_envs"]), _int(r["steps_per_s"]), _int(r["steps_per_s"] / r["num_envs"]),
         _us(r["p50_us"]), _us(r["p99_us"])]
        for r in rows
    ]  # fmt: skip
    return [
        "## Simulator core (no transport)",
        "",
        "`CoverageWorld.step` with random actions, paper observation; autoresets included (a 32x32 "
        "episode lasts longer, so it resets less often per step). "
        f"Medians over {rows[0]['repeats']} loops.",
        "",
        *_table(["grid", "obstacles", "envs", "env-steps/s", "step calls/s", "step p50 (µs)", "step p99 (µs)"], body),
        "",
    ]


def _channel(rows: list[dict[str, Any]]) -> list[str]:
    body = []
    for r in rows:
        echo, remote, local = r["echo"], r["remote"], r["in_process"]
        body.append([
            str(r["num_envs"]), _int(r["payload_bytes"]),
            f"{_us(echo['p50_us'])} / {_us(echo['p99_us'])}",
            f"{_us(remote['p50_us'])} / {_us(remote['p99_us'])}",
            f"{_us(local['p50_us'])}",
            _int(remote["steps_per_s"]), _int(local["steps_per_s"]),
            _ratio(r["ratios"]["remote_p50_over_echo_p50"]), _ratio(r["ratios"]["remote_over_in_process_steps"]),
        ])  # fmt: skip
    header = ["envs", "reply bytes", "echo p50 / p99 (µs)", "remote p50 / p99 (µs)", "in-process p50 (µs)",
              "remote env-steps/s", "in-process env-steps/s", "remote / echo p50", "remote / in-process steps/s"]  # fmt: skip
    return [
        "## Channel (Zenoh on loopback, simulator in another process)",
        "",
        "One step request per call, 5 obstacles, random actions. *echo*: a raw Zenoh query whose "
        "payload is a step reply's size, answered with the same bytes by a separate process (the "
        "floor). *remote*: `RemoteSession.step` on a `python -m covrl.sim_server serve` process. "
        f"*in-process*: `CoverageWorld.step`. The three loops are interleaved; medians over {rows[0]['echo']['repeats']} loops.",
        "",
        *_table(header, body),
        "",
        *_floors(rows),
    ]


def _floors(rows: list[dict[str, Any]]) -> list[str]:
    if "floors" not in rows[0]:
        return []
    body = [[str(r["num_envs"]), *(_us(r[kind]["p50_us"]) for kind in ("socket", "echo", "echo_low_latency", "remote", "remote_spin")),
             _ratio(r["floors"]["remote_over_socket"]), _ratio(r["floors"]["echo_low_latency_over_echo"]),
             _ratio(r["floors"]["remote_spin_over_echo"])] for r in rows]  # fmt: skip
    header = ["envs", "socket p50 (µs)", "echo p50", "low-latency echo p50", "remote p50", "remote, spinning client p50",
              "remote / socket", "low-latency echo / echo", "spinning remote / echo"]  # fmt: skip
    return [
        "Floors, in the same loops: *socket*, a raw TCP ping-pong of the same bytes with another Python "
        "process; *low-latency echo*, the echo with Zenoh's `transport/unicast/lowlatency` and QoS off on "
        "both sides; *spinning client*, `RemoteSession.step` through a `SimClient(spin=...)` that polls for "
        "its reply before blocking.",
        "",
        *_table(header, body),
        "",
    ]


def _train(rows: list[dict[str, Any]]) -> list[str]:
    body = []
    for r in rows:
        params = r["hyperparams"]
        body.append([
            r["setting"], str(r["n_envs"]),
            f"n_steps {params['n_steps']}, batch {params['batch_size']}, epochs {params['n_epochs']}",
            _int(r["remote"]["fps"]), _int(r["in_process"]["fps"]), _ratio(r["ratios"]["fps"]),
            _int(r["remote"]["rollout_fps"]), _int(r["in_process"]["rollout_fps"]), _ratio(r["ratios"]["rollout_fps"]),
            *_way_cells(r, "overlap", f" ({r['groups']})"), *_way_cells(r, "lookahead"),
        ])  # fmt: skip
    header = ["setting", "envs", "PPO", "remote fps", "in-process fps", "ratio",
              "remote rollout fps", "in-process rollout fps", "ratio",
              *(["overlapped fps (groups)", "ratio", "overlapped rollout fps", "ratio"] if "overlap" in rows[0] else []),
              *(["lookahead fps", "ratio", "lookahead rollout fps", "ratio"] if "lookahead" in rows[0] else [])]  # fmt: skip
    first = rows[0]
    return [
        "## PPO training (Stable-Baselines3)",
        "",
        "The same `RemoteVecEnv` class, fed by a `SimClient` (remote) or by `CoverageWorld` "
        "sessions in this process (in-process). *paper*: the paper's PPO hyperparameters "
        "(`trainer/hyperparams.py`) on one environment; *throughput*: 16 environments, "
        "`n_steps` 256, `batch_size` 1024, the rest the paper's. 5 obstacles, MLP 64-64, "
        f"torch on {first['torch_threads']} thread(s). *fps*: timesteps over the whole `learn` "
        "(rollouts and updates); *rollout fps*: timesteps over the rollout phases only. "
        f"{first['timesteps'] // first['hyperparams']['n_steps'] // first['n_envs']} rollouts per run, "
        f"medians over {first['remote']['repeats']} runs, remote and in-process alternating. "
        "*overlapped*: through Zenoh with the overlapped collector (`trainer/overlap.py`), the "
        "environments in the groups shown, one session each. *lookahead*: through Zenoh, each step "
        "answered from the simulator's previous reply, which predicts it for every action "
        "(`protocol/lookahead.py`, PROTOCOL.md 4.7), while its request is in flight.",
        "",
        *_table(header, body),
        "",
    ]


def _way_cells(row: dict[str, Any], kind: str, note: str = "") -> list[str]:
    """fps, ratio, rollout fps, ratio of one way of collecting (``overlap``, ``lookahead``), if it ran."""
    if kind not in row:
        return []
    way, ratios = row[kind], row[f"{kind}_ratios"]
    return [f"{_int(way['fps'])}{note}", _ratio(ratios["fps"]), _int(way["rollout_fps"]), _ratio(ratios["rollout_fps"])]


def _gym(rows: list[dict[str, Any]]) -> list[str]:
    body = [[r["kind"], str(r["num_envs"]), _int(r["steps_per_s"]), _ratio(r["over_remote_vec_env"])] for r in rows]
    return [
        "## Gymnasium vector environments",
        "",
        "16 environments, 5 obstacles, random actions, one local simulator process. *RemoteVecEnv*: "
        "SB3's batched VecEnv; *make_vec*: `gymnasium.make_vec(\"covrl/Coverage-v0\", num_envs=16)` "
        "(`CoverageVectorEnv`, one batched request per step); *SyncVectorEnv*: gymnasium's "
        "`SyncVectorEnv` over 16 `RemoteCoverageEnv` (one request per environment). "
        f"Medians over {rows[0]['repeats']} loops.",
        "",
        *_table(["vector env", "envs", "env-steps/s", "over RemoteVecEnv"], body),
        "",
    ]


def _update(rows: list[dict[str, Any]]) -> list[str]:
    body = [[r["variant"], str(r["minibatches"]), f"{r['ms_per_minibatch']:.2f}", _ratio(r["speedup"])] for r in rows]
    return [
        "## The PPO and A2C updates, by optimizer and loss",
        "",
        "One `PPO.train()` with the paper's Table 2 (batch 64, 10 epochs) on one filled rollout "
        "buffer of 2048 steps (16 environments x 128), from the same parameters each time. "
        "*for-loop*: SB3's default Adam; *foreach*: Adam's multi-tensor form; *fused*: Adam's "
        "fused kernel, covrl's default (same parameters within float rounding, "
        "`tests/test_fused_adam.py`); *compiled step*: each minibatch step (loss, gradient, clipping, "
        "Adam) compiled by `torch.compile` (`trainer/compiled_update.py`, what `covrl train` runs when "
        "300k steps or more are left; the same parameters within float rounding, `tests/test_compiled_update.py`; compiled "
        f"before timing). Medians over {rows[0]['repeats']} repeats, in alternation. Then A2C with Table 1 (one "
        "environment, `n_steps` 5: one update of five samples every five steps): SB3's `A2C.train()` against the "
        "whole update compiled (`trainer/compiled_a2c_update.py`, RMSprop's arithmetic), from the same parameters and "
        f"RMSprop state each time, medians over {rows[-1]['repeats']} in alternation.",
        "",
        *_table(["update", "minibatches", "ms per minibatch", "speed-up"], body),
        "",
    ]


def _teacher(rows: list[dict[str, Any]]) -> list[str]:
    body = [[str(r["lookahead"]), "this process" if r["processes"] == 0 else str(r["processes"]), f"{r['ms_per_state']:.2f}",
             _ratio(r["speedup"])] for r in rows]  # fmt: skip
    return [
        "## The imitation teacher's labelling",
        "",
        f"The `rollout` planner rating every move of {rows[0]['states']:,} states recorded on random 16 x 16 and "
        "24 x 24 layouts (`benchmarks/teacher.py`), robot after robot as a `covrl imitate` round labels them: in "
        "this process, and in a pool of worker processes (`agents/planner_pool.py`, `covrl imitate "
        "--teacher-processes`), looking one move (`rollout`) or two moves (`--teacher-lookahead 2`) ahead; the "
        f"same labels every way. Medians over {rows[0]['repeats']} repeats; the speed-up is against one move in this "
        "process. The pool also plans while the caller steps its environments, which this table leaves out.",
        "",
        *_table(["moves ahead", "processes", "ms per state", "speed-up"], body),
        "",
    ]


def _exp1(rows: list[dict[str, Any]]) -> list[str]:
    row = rows[0]
    update = "the minibatch step compiled, once before timing" if row["compiled"] else "SB3's own update"
    ways = (("lookahead", "through Zenoh, lookahead"), ("in_process", "in-process"))
    body = [[label, f"{row[kind]['seconds']:,.1f}", f"{row[kind]['rollout_seconds']:,.1f}", _int(row[kind]["fps"])]
            for kind, label in ways]  # fmt: skip
    body.append(["ratio (through Zenoh / in-process)", _ratio(row["ratio"]),
                 _ratio(row["lookahead"]["rollout_seconds"] / row["in_process"]["rollout_seconds"]), ""])  # fmt: skip
    return [
        "## The paper's Exp 1, whole",
        "",
        f"PPO with Table 2 on the open 9 x 9 grid, one environment, {row['steps']:,} steps, as `covrl train` "
        f"runs it (fused Adam; {update}; torch on one thread): through Zenoh with lookahead replies "
        "(`covrl train`'s default for one environment, the fastest way above), then in-process (the world "
        "in the trainer's process). One run of each (`benchmarks/exp1.py`).",
        "",
        *_table(["way", "wall time (s)", "of which rollouts (s)", "fps"], body),
        "",
    ]


def render(results: dict[str, Any]) -> str:
    """The Markdown report of ``results`` (as built by :func:`covrl.benchmarks.cli.run_bench`).

    :return: the whole document, ending with a newline
    """
    lines = [
        "# covrl benchmarks",
        "",
        f"Generated by `{results['command']}`; do not edit the tables by hand, run the command "
        "again. Numbers are medians over repeated loops; the machine is shared, see its load below.",
        "",
    ]
    if results.get("quick"):
        lines += ["**Quick run**: short loops, smoke-test numbers only.", ""]
    lines += _machine(results) + _targets(results)
    suites = results["suites"]
    for name, section in (("sim", _sim), ("channel", _channel), ("train", _train), ("gym", _gym), ("update", _update), ("teacher", _teacher), ("exp1", _exp1)):
        if suites.get(name):
            lines += section(suites[name])
    if PROFILE_NOTES.exists():
        lines += [PROFILE_NOTES.read_text().rstrip(), ""]
    return "\n".join(lines)
