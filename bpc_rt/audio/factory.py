"""The backend a config asks for: the loopback card or a PortAudio device."""

from __future__ import annotations

__all__ = ["make_backend"]


def make_backend(cfg, geo, plan, primary):
    """A started-nowhere backend for ``cfg.audio.backend`` (sounddevice imported only here)."""
    if cfg.audio.backend == "loopback":
        from .loopback import LoopbackBackend
        from .plant import build_plant
        from .faults import FaultInjector, schedule
        from ..progress import SlowNotice
        plant = build_plant(cfg, geo, plan, primary)
        events = schedule(cfg.loopback.faults.events, fs=plan.fs, block=plan.block, plan=plan)
        with SlowNotice("compiling the loopback card's kernels (first run after an "
                        "install or an edit)", after_s=2.0):
            return LoopbackBackend(plant, fs=plan.fs, block=plan.block,
                                   latency_blocks=cfg.loopback.latency_blocks,
                                   paced=cfg.loopback.paced, seed=cfg.loopback.seed,
                                   faults=FaultInjector(events, plant.n_out),
                                   dtype=cfg.loopback.plant_dtype)
    from .device import DeviceBackend
    a = cfg.audio
    return DeviceBackend(fs=plan.fs, block=plan.block, n_in=plan.n_in, n_out=plan.n_out,
                         device=a.device, host_api=a.host_api, latency=a.latency)
