"""Build a lerobot 0.4.4 policy config from `lerobot-train`'s --policy.* flags, as lerobot-train's parser does
(draccus, the policy type as its choice key), and print the config's fields as JSON; run in a subprocess by
tests/hooks/test_norm_stats_hooks.py.

    python lerobot_policy_config.py '[["--policy.type=pi0_fast", "--policy.dtype=bfloat16", ...], ...]'

The configuration modules are the installed lerobot's own, with their __post_init__ checks. Only the
package __init__ files of lerobot.policies and its sub-packages are skipped: they import every policy's
model code (groot needs diffusers; lerobot.configs.train needs pyserial), which this venv's lerobot,
installed without its dependencies, cannot import. One JSON line per list of flags: the config's
scalar fields, or {"error": <the parser's message>} where lerobot refuses a flag.
"""

import dataclasses
import json
import sys
import types
from importlib.util import find_spec
from pathlib import Path

POLICIES = ("pi0_fast", "pi0", "smolvla", "pi05")


def _import_configs() -> None:
    root = Path(next(iter(find_spec("lerobot").submodule_search_locations))) / "policies"
    for name, path in [("lerobot.policies", root), *((f"lerobot.policies.{d.name}", d) for d in root.iterdir())]:
        if path.is_dir() and not path.name.startswith("_"):
            package = types.ModuleType(name)
            package.__path__ = [str(path)]
            sys.modules[name] = package
    for policy in POLICIES:
        __import__(f"lerobot.policies.{policy}.configuration_{policy}")


def main(flag_lists: list[list[str]]) -> None:
    _import_configs()
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    @dataclasses.dataclass
    class Train:  # TrainPipelineConfig's `policy` field, alone
        policy: PreTrainedConfig

    for flags in flag_lists:
        try:
            config = draccus.parse(Train, args=flags).policy
        except (Exception, SystemExit) as e:  # draccus exits 2 on an unknown flag
            cause = f" ({e.__cause__ or e.__context__})" if e.__cause__ or e.__context__ else ""
            print(json.dumps({"error": f"{type(e).__name__}: {e}{cause}"}))
            continue
        fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
        scalars = {k: v for k, v in fields.items() if isinstance(v, int | float | str | Path)}
        print(json.dumps({"type": config.type, **scalars}, default=str))


if __name__ == "__main__":
    main(json.loads(sys.argv[1]))
