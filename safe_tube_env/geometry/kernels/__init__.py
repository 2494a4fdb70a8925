"""Compiled (numba, ``cache=True``) 2-D geometry kernels on plain float64 arrays, by family:

* :mod:`~safe_tube_env.geometry.kernels.jit`: the compile options;
* :mod:`~safe_tube_env.geometry.kernels.hull`: convex hulls;
* :mod:`~safe_tube_env.geometry.kernels.polygon`: polygon distances, clipping, separating lines;
* :mod:`~safe_tube_env.geometry.kernels.separation`: the separating-axis test;
* :mod:`~safe_tube_env.geometry.kernels.mvie`: the maximum-volume inscribed ellipse;
* :mod:`~safe_tube_env.geometry.kernels.iris_loop`: the whole IRIS loop.

The public wrappers live in :mod:`~safe_tube_env.geometry.ellipsoid` and
:mod:`~safe_tube_env.geometry.iris`. First use compiles the kernels (a few seconds); later
processes load them from the numba cache.
"""
