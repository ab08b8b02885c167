"""Check a simulator's presets before asking it for a session."""

from __future__ import annotations

from typing import Any

from covrl.protocol.errors import ProtocolError


def check_presets(client: Any, settings: dict[str, Any]) -> None:
    """
    Check that the simulator offers the presets ``settings`` ask for, before creating a session.

    :param client: a :class:`~covrl.protocol.client.SimClient` (its ``hello`` reply lists the presets); a
        client without one (an in-process stand-in) is not checked.
    :param settings: ``create`` settings; ``observation`` and ``reward`` default to ``"paper"``.
    :raises ProtocolError: ``invalid_settings`` naming the missing preset and what the simulator offers.
    """
    presets = (getattr(client, "hello", None) or {}).get("presets")
    if not isinstance(presets, dict):
        return
    sim = getattr(client, "sim_id", "") or "?"
    for kind in ("observation", "reward"):
        wanted = settings.get(kind) or "paper"
        offered = presets.get(kind)
        if isinstance(offered, list) and wanted not in offered:
            raise ProtocolError(
                "invalid_settings",
                f"simulator {sim} has no {kind} preset {wanted!r}: it offers {', '.join(map(str, offered)) or 'none'}",
            )
