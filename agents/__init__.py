"""Agents over the micropump environments: the seed's baseline drives (``baselines``), Fourier
drive waveforms (``waveforms``), evaluators (serial, process pool, Dask; ``evaluators``),
CMA-ES (``cmaes``), parameter sweeps (``sweep``) and stable-baselines3 training (``rl``, needs the
``rl`` extra)."""
