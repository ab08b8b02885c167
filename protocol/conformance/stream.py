"""The step stream (PROTOCOL.md section 6): Frames on the session's stream id, never its session id."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import zenoh

from covrl.protocol.codec import decode
from covrl.protocol.conformance.checks import CheckFailed, expect, expect_array, expect_in_space, field
from covrl.protocol.conformance.harness import Harness
from covrl.protocol.errors import ProtocolError
from covrl.protocol.keys import stream_all, stream_key

def check_stream(h: Harness) -> str:
    """With ``stream``, a subscriber on the session's stream key gets well-formed Frames;
    no frame is published under the session id or carries it (section 6)."""
    h.require("stream")
    n = 2
    info = h.create(**h.base_settings(num_envs=n))
    width, height = info.grid
    ours = stream_key(h.sim_id, info.stream)
    frames: list[Any] = []
    leaks: list[str] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with lock:
            if key == ours:
                frames.append(sample.payload.to_bytes())
            elif info.id in key:
                leaks.append(key)

    # Every stream of the simulator, as anyone may watch them: the session id must not show.
    subscriber = h.zsession.declare_subscriber(stream_all(h.sim_id), on_sample)
    try:
        h.reset(info)
        deadline = time.monotonic() + h.timeout
        while not frames:  # the simulator may publish only once it sees a matching subscriber
            expect(time.monotonic() < deadline, f"no Frame on the stream within {h.timeout:.1f} s")
            h.step(info, np.zeros(n, np.int64))
            time.sleep(0.05)
        time.sleep(0.2)  # let frames of the warm-up steps arrive before forgetting them
        with lock:
            frames.clear()
        expected = [h.reset(info)] + [h.step(info, np.array([2, 0], np.int64)) for _ in range(3)]
        while len(frames) < len(expected):
            expect(time.monotonic() < deadline + h.timeout,
                   f"{len(frames)} Frames for {len(expected)} operations with a subscriber listening")
            time.sleep(0.02)
    finally:
        subscriber.undeclare()
    expect(not leaks, f"Frames published under the session id ({leaks[0] if leaks else ''}); use the stream id")
    decoded = []
    for raw in frames[:len(expected)]:
        try:
            decoded.append(decode(raw))
        except ProtocolError as exc:
            raise CheckFailed(f"a Frame cannot be decoded: {exc.message}") from None
    seqs = []
    for frame, (kind, reply) in zip(decoded, zip(["reset", "step", "step", "step"], expected)):
        expect(field(frame, "stream", "Frame") == info.stream, "Frame stream is not the stream id of the create reply")
        expect(not any(isinstance(value, str) and info.id in value for value in frame.values()),
               "a Frame carries the session id (a secret that grants control of the session)")
        seqs.append(field(frame, "seq", "Frame"))
        expect(field(frame, "kind", "Frame") == kind, f"Frame kind {frame['kind']!r}, expected {kind!r}")
        index = field(frame, "index", "Frame")
        expect(isinstance(index, np.ndarray) and index.dtype.str == "<i4" and index.ndim == 1, "Frame index must be Array[k] <i4")
        k = len(index)
        for key, shape, dtype in (("position", [k, 2], "<i4"), ("covered", [k], "<i4"), ("coverable", [k], "<i4"),
                                  ("steps", [k], "<i4"), ("reward", [k], "<f4"), ("done", [k], "|b1"),
                                  ("grid", [k, height, width], "|u1")):
            expect_array(field(frame, key, "Frame"), f"Frame {key}", shape, dtype)
        step_number = len(seqs) - 1  # frames are [reset, step, step, step]
        expect(np.all(frame["steps"] == step_number), f"Frame steps {frame['steps'].tolist()}, expected {step_number}")
        expect(not np.any(frame["done"]), f"Frame done {frame['done'].tolist()} though no episode ended")
        if kind == "reset":
            expect(np.all(frame["reward"] == 0), f"reset Frame reward {frame['reward'].tolist()}, expected 0")
        else:
            expect(np.allclose(frame["reward"], reply["reward"][index]), "step Frame reward differs from the step reply's")
        expect(np.all(frame["grid"] <= 3), "Frame grid holds values above 3")
        expect_in_space(field(frame, "obs", "Frame"), info.observation_space, k, "Frame obs")
        positions = reply["info"]["position"][index]
        expect(np.array_equal(frame["position"], positions), f"Frame position {frame['position'].tolist()} differs from the {kind} reply's")
        for j, (x, y) in enumerate(frame["position"].tolist()):
            expect(frame["grid"][j, y, x] == 1, f"Frame grid [{y}][{x}] (the robot's cell) is not covered free (1)")
    expect(all(type(s) is int for s in seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs))),
           f"Frame seq must count up by one, got {seqs}")
    return f"{len(decoded)} Frames (seq {seqs}) well formed and matching the replies"
