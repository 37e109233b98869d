"""The backend a config asks for: the loopback card or a PortAudio device."""

from __future__ import annotations

__all__ = ["make_backend"]


def _plant_thread(choice: str, light: bool, paced: bool) -> bool:
    """``loopback.plant_thread``: on, off, or auto: on when the process may use 2 CPUs, the
    card runs unpaced (paced, the plant is a few per cent of the period: no need for a
    second core that spins), and the callback is not ``light`` (identification's only
    plays and records)."""
    if choice != "auto":
        return choice == "on"
    if light or paced:
        return False
    import os
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return (n or 1) >= 2


def make_backend(cfg, geo, plan, primary, *, light_callback: bool = False):
    """A started-nowhere backend for ``cfg.audio.backend`` (sounddevice imported only here);
    ``light_callback``: the callback does little (identification), see ``_plant_thread``."""
    if cfg.audio.backend == "loopback":
        from .loopback import LoopbackBackend
        from .plant import build_plant
        from .faults import FaultInjector, schedule
        plant = build_plant(cfg, geo, plan, primary)
        events = schedule(cfg.loopback.faults.events, fs=plan.fs, block=plan.block, plan=plan)
        return LoopbackBackend(plant, fs=plan.fs, block=plan.block,
                               latency_blocks=cfg.loopback.latency_blocks,
                               paced=cfg.loopback.paced, seed=cfg.loopback.seed,
                               faults=FaultInjector(events, plant.n_out),
                               dtype=cfg.loopback.plant_dtype,
                               plant_thread=_plant_thread(cfg.loopback.plant_thread,
                                                          light_callback,
                                                          cfg.loopback.paced))
    from .device import DeviceBackend
    a = cfg.audio
    return DeviceBackend(fs=plan.fs, block=plan.block, n_in=plan.n_in, n_out=plan.n_out,
                         device=a.device, host_api=a.host_api, latency=a.latency)
