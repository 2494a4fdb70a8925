"""Nominal vs tube MPC on the paper's scenarios: see :mod:`safe_tube_env.evaluation`.

Usage::

    python benchmarks/nominal_vs_tube.py --episodes 3 --workers 2 \
        --out benchmarks/results/nominal_vs_tube
"""

import sys

from safe_tube_env.evaluation import main

if __name__ == "__main__":
    sys.exit(main())
