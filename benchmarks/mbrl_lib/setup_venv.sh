#!/usr/bin/env bash
# Creates a throwaway virtualenv holding mbrl-lib 0.2.0 (PyPI package `mbrl`),
# for the side-by-side benchmarks only. mbrl is never a dependency of
# mbexplore: it lives in its own environment, outside the repository.
#
#   bash benchmarks/mbrl_lib/setup_venv.sh            # -> /tmp/mbrl-venv
#   MBRL_VENV=/some/dir bash benchmarks/mbrl_lib/setup_venv.sh
#
# Why the pins look odd: mbrl 0.2.0 declares hydra-core==1.0.3 and
# omegaconf<2.1, which do not import on Python 3.11. Installed with
# --no-deps beside hydra-core 1.3 / omegaconf 2.3 its planner and model code
# work, provided the configs it instantiates carry `_recursive_: False`
# (benchmarks/mbrl_lib/*.py do that). Its other declared requirements
# (jupyter, pytest, sk-video, matplotlib, imageio, tensorboard) are not
# imported on the PETS path and are left out; the list below is what its
# modules import at load time on that path.
set -euo pipefail

VENV="${MBRL_VENV:-/tmp/mbrl-venv}"
PYTHON="${PYTHON:-python3}"
TORCH_VERSION="${TORCH_VERSION:-2.13.0}"

rm -f "$VENV/.mbexplore-bench-ready"
if [[ ! -x "$VENV/bin/python" ]]; then
    "$PYTHON" -m venv "$VENV"
fi
PIP=("$VENV/bin/python" -m pip install --quiet)

"${PIP[@]}" --upgrade pip
"${PIP[@]}" "torch==${TORCH_VERSION}"
# pip reports mbrl's unmet pins (hydra-core==1.0.3, omegaconf<2.1, jupyter,
# ...) as a "dependency conflict" below: expected, see the top of this file.
"${PIP[@]}" --no-deps "mbrl==0.2.0"
# gymnasium 0.26.3 still uses numpy 1.x names (np.bool8), hence numpy<2.
"${PIP[@]}" \
    "hydra-core==1.3.*" \
    "omegaconf==2.3.*" \
    "gymnasium==0.26.3" \
    "numpy<2" \
    "termcolor>=1.1" \
    "tqdm>=4.48" \
    "packaging"
# Only for time_to_solve.py: mbrl-lib's environment handler (mbrl.util.mujoco)
# imports gymnasium's MuJoCo module, and with it mujoco, glfw and imageio,
# even for its pure-Python continuous cart-pole.
"${PIP[@]}" "mujoco<3" glfw imageio

# Smoke import of everything the benchmarks use.
"$VENV/bin/python" - <<'PY'
import hydra, omegaconf, gymnasium, numpy, torch
import mbrl, mbrl.models, mbrl.planning, mbrl.util.common, mbrl.algorithms.pets
import mbrl.env.cartpole_continuous, mbrl.env.reward_fns, mbrl.env.termination_fns
import mbrl.util
mbrl.util.create_handler_from_str("cartpole_continuous")
print(f"mbrl {mbrl.__version__}, torch {torch.__version__}, hydra {hydra.__version__}, "
      f"omegaconf {omegaconf.__version__}, gymnasium {gymnasium.__version__}, numpy {numpy.__version__}")
PY
# The benchmarks take the venv as ready only with this file (benchlib.MBRL_READY_MARKER):
# a run of this script cut short is redone rather than half-used.
touch "$VENV/.mbexplore-bench-ready"
echo "mbrl-lib venv ready: $VENV/bin/python"
