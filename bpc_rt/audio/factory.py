"""The backend a config asks for: the loopback card or a PortAudio device."""

from __future__ import annotations

__all__ = ["make_backend"]


def make_backend(cfg, geo, plan, primary, card_primary=None):
    """A started-nowhere backend for ``cfg.audio.backend`` (sounddevice imported only here).

    In a multirate run (:mod:`bpc_rt.multirate`) the card runs at the card's rate and
    a :class:`~bpc_rt.audio.multirate_card.MultirateCard` over it at the control rate;
    with ``card_primary`` (a PrimarySignal at the card's rate) that card plays it on
    ``plan.pri_out`` and gives it, decimated, as one more input column.
    """
    if plan.ratio == 1:
        return _card(cfg, geo, plan, primary)
    from ..multirate import chain_for
    from .multirate_card import MultirateCard
    chain = chain_for(cfg)
    return MultirateCard(_card(cfg, geo, plan.card_plan(), primary), chain, primary=card_primary,
                         pri_out=plan.pri_out)


def _card(cfg, geo, plan, primary):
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
