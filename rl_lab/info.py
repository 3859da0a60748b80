"""``rl-lab-info``: every registered env, agent and schedule, and who provides it.

    rl-lab-info            # the tables, without importing any plugin code
    rl-lab-info --check    # also import every entry point: a broken plugin shows its error

Names come from rl-lab itself and from installed packages' entry points
(groups ``rl_lab.envs``, ``rl_lab.agents``, ``rl_lab.schedules``); the
``config`` column says whether Hydra finds the matching option
(``conf/<group>/<name>.yaml``, from rl-lab or a plugin's search-path plugin),
i.e. whether ``rl-lab <group>=<name>`` can be composed. Hydra's own plugins
(search paths, launchers, sweepers) are listed by ``rl-lab --info plugins``.

A second table says which agents fit which spaces: the action spaces an agent
acts in (its ``action_spaces``), what it needs of the observation space (its
``observations``) and the envs it is limited to (``only_envs``), with the
action space of each built-in env and of Gymnasium's classic-control ids
(``env=gym env.id=<id>``). A plugin agent's row needs its import: ``--check``.
"""

from __future__ import annotations

import argparse
import sys
from importlib import metadata

from rl_lab import registry
from rl_lab.registry import PluginLoadError, RegistryError

KINDS = {"env": registry.envs, "agent": registry.agents, "schedule": registry.schedules}


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "?"


def _summary(package: str) -> str:
    try:
        return metadata.metadata(package).get("Summary") or ""
    except metadata.PackageNotFoundError:
        return ""


def config_options() -> dict[str, set[str]]:
    """The options Hydra can compose in each group, through rl-lab's search path."""
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from rl_lab.config import register_configs

    register_configs()
    with initialize_config_module("rl_lab.conf", version_base="1.3"):
        loader = GlobalHydra.instance().config_loader()
        return {kind: set(loader.get_group_options(kind)) for kind in KINDS}


def rows(*, check: bool = False) -> list[dict[str, str]]:
    """One row per registered name; ``check=True`` imports each entry point."""
    options = config_options()
    out = []
    for kind, reg in KINDS.items():
        for entry in reg.entries():  # raises RegistryError on a name registered twice
            spec = entry.entry_point if isinstance(entry.entry_point, str) else repr(entry.entry_point)
            row = {
                "kind": kind,
                "name": entry.name,
                "package": f"{entry.provider} {_version(entry.provider)}",
                "config": "yes" if entry.name in options[kind] else "MISSING",
                "entry point": spec,
                # entry points carry no description: a plugin's is its package summary
                "description": entry.description or _summary(entry.provider),
            }
            if check:
                try:
                    reg.load(entry.name)
                    row["import"] = "ok"
                except PluginLoadError as exc:
                    row["import"] = f"FAILED: {exc}"
            out.append(row)
    return out


# the classic-control ids rl-lab tests through env=gym (any registered id works)
GYM_IDS = ("Acrobot-v1", "CartPole-v1", "MountainCar-v0", "MountainCarContinuous-v0", "Pendulum-v1")


def space_rows(*, check: bool = False) -> list[dict[str, str]]:
    """One row per agent: the action spaces it acts in, what it needs of the observations, and
    which of the envs below it fits; a plugin's agent only with ``check`` (it must be imported)."""
    envs = env_spaces()
    out = []
    for entry in registry.agents.entries():
        if entry.provider != "rl-lab" and not check:
            out.append({"agent": entry.name, "actions": "? (rl-lab-info --check)", "observations": "?", "fits": "?"})
            continue
        try:
            cls = registry.agents.load(entry.name)
        except PluginLoadError as exc:
            out.append({"agent": entry.name, "actions": f"FAILED: {exc}", "observations": "", "fits": ""})
            continue
        kinds = getattr(cls, "action_spaces", ("discrete",))
        only = getattr(cls, "only_envs", None)
        fits = [name for name, (kind, _) in envs.items() if kind in kinds
                and (only is None or name.split(" ")[0].removeprefix("env=") in only)]
        fits = [n.split("env.id=")[-1] if "env.id=" in n else n.removeprefix("env=") for n in fits]
        out.append({"agent": entry.name, "actions": ", ".join(k.capitalize() for k in kinds),
                    "observations": getattr(cls, "observations", "any Box")
                    + (f"; env={', env='.join(only)} only" if only else ""),
                    "fits": ", ".join(fits)})
    return out


def env_spaces() -> dict[str, tuple[str, str]]:
    """``{"env=cartpole": ("discrete", "Discrete(2)"), "env=gym env.id=Pendulum-v1": ("box", ...)}``:
    the built-in envs at their defaults and the classic-control ids."""
    from rl_lab.config import SCHEMAS
    from rl_lab.experiment import space_kind

    out = {}
    cases = [(f"env={name}", schema()) for name, schema in SCHEMAS["env"].items() if name != "gym"]
    cases.append(("env=dpoac env.force_levels=null", SCHEMAS["env"]["dpoac"](force_levels=None)))
    cases += [(f"env=gym env.id={i}", SCHEMAS["env"]["gym"](id=i)) for i in GYM_IDS]
    for label, cfg in cases:
        env = registry.envs.load(cfg.name)(cfg, 1)
        out[label] = (space_kind(env.single_action_space), str(env.single_action_space))
        env.close()
    return out


def format_table(table: list[dict[str, str]]) -> str:
    """Plain aligned columns (the last column is not padded).

    >>> print(format_table([{"kind": "agent", "name": "q"}, {"kind": "env", "name": "cartpole"}]))
    kind   name
    agent  q
    env    cartpole
    """
    columns = list(table[0])
    widths = {c: max(len(c), *(len(r[c]) for r in table)) for c in columns}
    lines = []
    for values in [{c: c for c in columns}, *table]:
        cells = [values[c].ljust(widths[c]) for c in columns[:-1]] + [values[columns[-1]]]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rl-lab-info", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="import every entry point and report failures")
    args = parser.parse_args(argv)
    try:
        table = rows(check=args.check)
    except RegistryError as exc:  # two packages registering one name
        print(f"rl-lab-info: error: {exc}", file=sys.stderr)
        return 2
    print(format_table(table))
    print("\nWhich agents fit which spaces (env=gym takes any registered Gymnasium id):")
    print(format_table([{"env": name, "action space": text} for name, (_, text) in env_spaces().items()]))
    print()
    print(format_table(space_rows(check=args.check)))
    print("\nHydra plugins (config search paths, launchers, sweepers): rl-lab --info plugins")
    missing = [r for r in table if r["config"] != "yes"]
    if missing:
        names = ", ".join(f"{r['kind']}={r['name']}" for r in missing)
        print(f"no Hydra config option for: {names} (the package ships no conf/<group>/<name>.yaml)")
    failed = [r for r in table if r.get("import", "ok") != "ok"]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
