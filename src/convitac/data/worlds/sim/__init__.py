"""The sim world: pybullet camera frames and Taxim GelSight frames of 3-D objects, on a CPU.

Needs the ``sim`` extra (``pip install 'convitac[sim]'``: pybullet, taxim[jax-cpu], trimesh);
without it :func:`~convitac.data.worlds.sim.world.require_sim` names the extra. See
:mod:`~convitac.data.worlds.sim.world` for what it models.
"""
