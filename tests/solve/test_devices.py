"""All CPU cores by default (issue 15): `import jaxrail` computes nothing, so
`jaxrail.use_cpu_cores()` can still make one JAX CPU device per usable core;
the command line does that for the commands that run the ensemble engine.

Each check runs in a fresh Python, since JAX fixes its devices when it starts.
"""

import json
import os
import subprocess
import sys

from jaxrail.solve.devices import usable_cpus


def _python(code: str, **env) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
    clean.update(env, JAX_PLATFORMS="cpu")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=clean)


def test_importing_every_layer_starts_no_jax_backend():
    """After importing the whole package JAX's device count can still be set
    (it raises once any JAX computation ran)."""
    code = (
        "import jax, jaxrail, jaxrail.cli.main, jaxrail.studies.paper, jaxrail.studies.basin, "
        "jaxrail.studies.chaos, jaxrail.fitting, jaxrail.fitting.synth\n"
        "jax.config.update('jax_num_cpu_devices', 3)\n"
        "print(len(jax.devices()))"
    )
    r = _python(code)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split()[-1] == "3"


def test_use_cpu_cores_makes_one_device_per_usable_cpu():
    r = _python("import jax, jaxrail; n = jaxrail.use_cpu_cores(); print(n, len(jax.devices('cpu')))")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == [str(usable_cpus())] * 2


def test_a_count_set_in_the_environment_is_kept():
    r = _python("import jax, jaxrail; print(jaxrail.use_cpu_cores(), len(jax.devices()))", JAX_NUM_CPU_DEVICES="3")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["3", "3"]


def test_too_late_is_an_error_that_says_what_to_do():
    code = (
        "import jax, jax.numpy as jnp, jaxrail\n"
        "jnp.ones(2).block_until_ready()\n"
        "print(jaxrail.use_cpu_cores(3, strict=False))\n"
        "jaxrail.use_cpu_cores(3)\n"
    )
    r = _python(code)
    assert r.returncode != 0
    assert r.stdout.split() == ["1"]  # not strict: the one device JAX started with
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("RuntimeError") and "use_cpu_cores()" in last and "JAX_NUM_CPU_DEVICES=3" in last


def test_the_ensemble_command_uses_every_core_without_being_told(tmp_path):
    """As a user types it: no environment variable, the engine's devices are
    the usable CPUs (a tiny ensemble on a 0.2 m barrel)."""
    code = (
        "import sys; from jaxrail.cli import main; "
        "sys.exit(main(['ensemble', '--example', '4', '--n', '8', '--set', 'launcher.L_b=0.2', '--lanes', '8', "
        "'--json', '--no-progress']))"
    )
    r = _python(code)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["devices"] == usable_cpus()
    assert out["completed"] == 8
