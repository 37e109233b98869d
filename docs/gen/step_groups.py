"""The normalised step across groupings: the same ``control.step`` with one full group
and with the configured groups, and the step rescaled by the sources per group.

The kernel divides the step by the filtered-reference power summed over a whole group,
``P_g = L P_x sum_{(m,j) in g} ||g_mj||^2``, which grows as (mics x sources) of the
group, while the curvature a source's filter sees grows only as the group's mics: the
per-source rate goes as ``step / J_g``. This prints the attenuation reached at the
error mics for each, side by side.

    .venv/bin/python docs/gen/step_groups.py [--config F] [--duration 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from bpc_rt.cli import _default_config
from bpc_rt.config import load_config
from bpc_rt.errors import SafetyTrip
from bpc_rt.modes.control import run_control


def run(cfg, step, groups, duration):
    geo = dataclasses.replace(cfg.geometry, groups=groups)
    c = dataclasses.replace(cfg.control, step=step)
    try:
        rep = run_control(dataclasses.replace(cfg, geometry=geo, control=c),
                          duration=duration, out=lambda s: None, force=True).report
        return f"{rep['mean_attenuation_mics_db']:.1f} dB"
    except SafetyTrip as exc:
        return f"TRIP ({exc})"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config")
    p.add_argument("--duration", type=float, default=20.0)
    a = p.parse_args(argv)
    cfg = load_config(a.config or _default_config())
    step = cfg.control.step
    groups = cfg.geometry.groups
    J = cfg.geometry.n_mics
    sizes = [len(g.sources) for g in groups] if groups else [J]
    mean_j = sum(sizes) / len(sizes)
    print(f"step {step:g}, {a.duration:g} s, tone {cfg.signal.frequency_hz:g} Hz, "
          f"groups of {sizes} sources")
    print(f"  configured groups, step {step:g}: {run(cfg, step, groups, a.duration)}")
    print(f"  one full group,    step {step:g}: {run(cfg, step, None, a.duration)}")
    scaled = step * J / mean_j
    print(f"  one full group,    step {scaled:.3g} (x {J}/{mean_j:g} sources per group): "
          f"{run(cfg, scaled, None, a.duration)}")
    from bpc_rt.audio.plant import model_paths
    from bpc_rt.geometry import build_geometry
    from bpc_rt.modes.control_run import nominal_power
    from bpc_rt.plan import make_plan
    geo = build_geometry(cfg.geometry)
    plan = make_plan(cfg, geo)
    g = model_paths(cfg, geo, plan)
    one = dataclasses.replace(plan, groups=((tuple(range(plan.n_mics)),
                                             tuple(range(plan.n_sources))),))
    ratio = nominal_power(g, one, 1.0, 1) / nominal_power(g, plan, 1.0, 1)
    print(f"  one full group,    step {step * ratio:.3g} (x {ratio:.2f}, the ratio of the "
          f"normalisation divisors): {run(cfg, step * ratio, None, a.duration)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
