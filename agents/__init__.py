"""Agents over the micropump environments: the paper's baseline drives (``baselines``), Fourier
drive waveforms (``waveforms``), evaluators (serial, process pool, Dask; ``evaluators``),
CMA-ES (``cmaes``), parameter sweeps (``sweep``) and stable-baselines3 training (``rl``, needs the
``rl`` extra)."""
