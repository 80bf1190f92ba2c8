#!/usr/bin/env python3
"""Write results/manifest.json, the index of the shipped results: one entry for each run folder
(results/rl, results/cmaes, results/reproduce) and for each result file (results/benchmarks,
results/studies). results/runs/ (the leaderboard's trainings, in progress) and
results/leaderboard/ (its tables) are left out.

    python results/make_manifest.py            # (re)write results/manifest.json
    python results/make_manifest.py --check    # exit 1 if the file is not what it would write

An RL entry comes from its folder's meta.json and the <name>_evaluation.json beside it, and
its folder must be named rl_name(meta), the naming rule in results/README.md. The tables
below hold what the folders do not record: the CMA-ES runs' options, the commands that
docs/ gives, the scores the docs quote for runs that have no evaluation file, and each
entry's path before the move out of docs/ (old_path; the paths recorded inside the older
artefacts are those old paths, and renamed() maps them to the new ones).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
# the env `micropump train` makes unless told (micropump_env.registration.BASE_ID; the script
# runs without the package installed, and tests/test_results_manifest.py checks the two agree)
DEFAULT_ENV_ID = "PeristalticPump-v1"

# the keys of every entry, in this order
FIELDS = ("name", "path", "kind", "env_id", "variant", "algo", "backend", "recipe", "seeds",
          "steps", "score", "score_source", "evaluation", "command", "command_source", "note",
          "old_path")
# results/ subfolder: (kind, what it holds)
KINDS = {"rl": ("rl", "folder"), "cmaes": ("cmaes", "folder"),
         "gradient": ("gradient", "folder"), "open_loop": ("open_loop", "folder"),
         "apg": ("apg", "folder"),
         "reproduce": ("reproduce", "folder"), "benchmarks": ("benchmark", "file"),
         "studies": ("study", "file")}
# not indexed: the leaderboard's trainings in progress (results/train_leaderboard.sh) and its
# tables (agents/leaderboard.py), which read this manifest
SKIP = {"runs", "leaderboard"}
RANDOMIZED = {"positions": 0.5, "trap_k": [0.5, 2.0], "force_bound": [0.7, 1.3]}
WAVE_K3 = "results/cmaes/wave-K3_caseII_400ev/best.json"

# -- RL: the names before the move (the new ones follow from meta.json, rl_name) -------------
RL_OLD = {
    "ppo_caseII_65k_s0": "docs/rl_ppo_caseII_s0",
    "ppo_caseII_65k_s1": "docs/rl_ppo_caseII_s1",
    "ppo_caseV_32k_s1": "docs/rl_ppo_caseV_s1",
    "ppo_caseV_32k_s2": "docs/rl_ppo_caseV_s2",
    "ppo-nonorm_caseII_32k_s0": "docs/rl_ppo_nonorm_caseII_s0",
    "ppo-builtin-2env_caseII_24k_s0": "docs/rl_ppo_peristaltic",
    "ppo-residual_caseII_32k_s0": "docs/rl_ppo_residual_caseII_s0",
    "ppo-residual_caseII_32k_s1": "docs/rl_ppo_residual_caseII_s1",
    "ppo-residual_caseII_32k_s2": "docs/rl_ppo_residual_caseII_s2",
    "ppo-residual_caseII-randomized_32k_s0": "docs/rl_ppo_residual_randomized_caseII_s0",
    "ppo-gsde-std-2_caseII_65k_s0": "docs/rl_ppo_sde65k_caseII_s0",
    "ppo-gsde-std-2_caseII_32k_s0": "docs/rl_ppo_sde_caseII_s0",
    "ppo-gsde-std-2_caseV_32k_s0": "docs/rl_ppo_sde_caseV_s0",
    "ppo-gsde-std0_caseII_32k_s0": "docs/rl_ppo_sde_std0_caseII_s0",
    "rllib-ppo_caseII_98k_s0": "docs/rl_rllib_ppo_caseII_s0",
    "rllib-ppo_caseII_98k_s1": "docs/rl_rllib_ppo_caseII_s1",
    "rllib-ppo_caseV_65k_s0": "docs/rl_rllib_ppo_caseV_s0",
    "rllib-ppo_caseV_32k_s1": "docs/rl_rllib_ppo_caseV_s1",
    "rllib-ppo_caseV_65k_s2": "docs/rl_rllib_ppo_caseV_s2",
    "sac-gsde-std-3_caseII_32k_s0": "docs/rl_sac_caseII_s0",
    "sac-gsde-std-3_caseV_16k_s0": "docs/rl_sac_caseV_s0",
}
# runs trained to a first budget and then continued with --resume as planned (docs/rl.md);
# other resumed_from steps in meta.json are continuations after an interruption
RL_EXTENDED = {"ppo-gsde-std-2_caseII_65k_s0": 32768, "rllib-ppo_caseII_98k_s0": 32768,
               "rllib-ppo_caseV_65k_s0": 32768}
RL_NOTES = {
    "ppo-gsde-std-2": "ppo_sde.yml with log_std_init=-2 in its policy_kwargs (RL Zoo's value; "
                      "the file now starts at 0, the ppo-gsde-std0 recipe)",
    "ppo-nonorm": "ppo.yml with normalize: false (no VecNormalize)",
    "rllib-ppo": "ppo.yml's PPO settings on RLlib, which takes no VecNormalize and learns a "
                 "state-dependent std (docs/rl.md)",
    "ppo-builtin-2env": "before the hyperparameter files: the train command's built-in PPO "
                        "settings of the time (n_steps 64, batch 64) on 2 SubprocVecEnv "
                        "workers (docs/agents.md)",
}
RL_SCORES = {  # quoted by the docs for runs without an evaluation file
    "ppo-builtin-2env_caseII_24k_s0": (1.21, "docs/agents.md: micropump evaluate --episodes 2, "
                                             "mean return 2.617 over the paper's drive's 2.158"),
}
RL_COMMAND_SOURCE = {"ppo-builtin-2env_caseII_24k_s0": "docs/agents.md"}

# -- CMA-ES: folders record no options, so they are given here (docs/agents.md, rl.md,
#    thermal.md); steps = the evaluations of best.json ------------------------------------------
_CMAES = "micropump optimize cmaes --env PeristalticPump-v0 "
_PE30 = """micropump optimize cmaes --env-kwargs '{"case": "II", "peclet": 30, \
"steps_per_period": 384}' --K 3 --space wave --noise --budget 300 """
CMAES = {
    "fourier-K1_gear_48ev": dict(
        old="docs/cmaes_gear_K1", env_id="GearPump-v0",
        recipe={"space": "fourier", "K": 1, "restart_mode": "ipop", "restarts": 0},
        score=0.955, score_source="docs/agents.md (best over the paper's drive)",
        note="not documented: docs/agents.md names it only ('a 48-evaluation IPOP run')"),
    "fourier-K1-bipop_gear_160ev": dict(
        old="docs/cmaes_gear_K1_bipop", env_id="GearPump-v0",
        recipe={"space": "fourier", "K": 1, "restart_mode": "bipop", "restarts": 3,
                "evaluator": "pool"},
        score=0.990, score_source="docs/agents.md (best_over_baseline; at the paper preset "
                                  "0.988, paper_confirmation.json)",
        command="micropump optimize cmaes --env GearPump-v0 --budget 160 --restart-mode bipop "
                "--restarts 3 --evaluator pool --out results/cmaes/fourier-K1-bipop_gear_160ev",
        command_source="docs/agents.md"),
    "fourier-K1-noscales_caseII_240ev": dict(
        old="docs/cmaes_peristaltic_K1", env_id="PeristalticPump-v0",
        recipe={"space": "fourier", "K": 1, "scales": False},
        score=1.087, score_source="docs/agents.md (best over the paper's drive after 240)",
        note="not documented: docs/agents.md describes it (the per-particle K = 1 space, one "
             "step size for all parameters, 240 evaluations)"),
    "fourier-K3-noscales_caseII_400ev": dict(
        old="docs/cmaes_peristaltic_K3", env_id="PeristalticPump-v0",
        recipe={"space": "fourier", "K": 3, "scales": False, "sigma0": 0.3}, seeds=[1],
        score=0.56, score_source="docs/agents.md (best over the paper's drive after 400)",
        note="not documented: docs/agents.md describes it (43 parameters, one step size); "
             "seed and sigma0 from its checkpoint.pkl"),
    "fourier-K1-bipop_caseII_600ev": dict(
        old="docs/cmaes_peristaltic_fourier_K1_bipop", env_id="PeristalticPump-v0",
        recipe={"space": "fourier", "K": 1, "restart_mode": "bipop", "restarts": 6,
                "evaluator": "pool"},
        score=1.29, score_source="docs/agents.md (best_over_baseline)",
        command=_CMAES + "--space fourier --K 1 --restart-mode bipop --restarts 6 --budget 600 "
                         "--evaluator pool --out results/cmaes/fourier-K1-bipop_caseII_600ev",
        command_source="docs/agents.md"),
    "wave-K3_caseII_400ev": dict(
        old="docs/cmaes_peristaltic_wave_K3", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "evaluator": "pool"},
        score=1.81, score_source="docs/agents.md (best_over_baseline; at the paper preset "
                                 "1.825, paper_confirmation.json)",
        command=_CMAES + "--K 3 --budget 400 --evaluator pool "
                         "--out results/cmaes/wave-K3_caseII_400ev",
        command_source="docs/agents.md"),
    "wave-K3-power1_caseII_400ev": dict(
        old="docs/cmaes_peristaltic_wave_K3_power1", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "power_budget": 1.0, "evaluator": "pool"},
        score=1.54, score_source="docs/agents.md (best_over_baseline; at the paper preset "
                                 "1.532, paper_confirmation.json)",
        command=_CMAES + "--K 3 --budget 400 --power-budget 1.0 --evaluator pool "
                         "--out results/cmaes/wave-K3-power1_caseII_400ev",
        command_source="docs/agents.md"),
    "wave-K3-noscales-sigma0.25_caseII_400ev": dict(
        old="docs/cmaes_peristaltic_wave_K3_noscales", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "scales": False, "sigma0": 0.25, "evaluator": "pool"},
        score=1.58, score_source="docs/agents.md (best_over_baseline)",
        command=_CMAES + "--K 3 --budget 400 --sigma0 0.25 --no-scales --evaluator pool "
                         "--out results/cmaes/wave-K3-noscales-sigma0.25_caseII_400ev",
        command_source="docs/agents.md"),
    "wave-K3-noise_caseII_400ev": dict(
        old="docs/cmaes_peristaltic_wave_K3_noise", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "noise": True, "evaluator": "pool"},
        score=1.74, score_source="docs/agents.md (best_over_baseline of the search mean)",
        command=_CMAES + "--K 3 --noise --budget 400 --evaluator pool "
                         "--out results/cmaes/wave-K3-noise_caseII_400ev",
        command_source="docs/agents.md"),
    "wave-K3_caseV_400ev": dict(
        old="docs/cmaes_peristaltic_wave_K3_caseV", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "evaluator": "pool"},
        score=1.97, score_source="docs/rl.md (over the paper's wave, periods 2-4)",
        command="""micropump optimize cmaes --env-kwargs '{"case": "V"}' --K 3 --budget 400 \
--evaluator pool --out results/cmaes/wave-K3_caseV_400ev""",
        command_source="docs/rl.md"),
    "wave-K3-noise_caseII-Pe30_300ev": dict(
        old="docs/cmaes_thermal_Pe30", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "noise": True, "evaluator": "batched",
                "env_kwargs": {"peclet": 30, "steps_per_period": 384}},
        score="thermal", command=_PE30 + "--evaluator batched "
                                         "--out results/cmaes/wave-K3-noise_caseII-Pe30_300ev",
        command_source="docs/thermal.md"),
    "wave-K3-noise-warm-sigma0.3_caseII-Pe30_300ev": dict(
        old="docs/cmaes_thermal_Pe30_warm", env_id="PeristalticPump-v0",
        recipe={"space": "wave", "K": 3, "noise": True, "sigma0": 0.3, "x0": WAVE_K3,
                "evaluator": "batched", "env_kwargs": {"peclet": 30, "steps_per_period": 384}},
        score="thermal", command=_PE30 + f"--sigma0 0.3 --x0 {WAVE_K3} --evaluator batched "
                                         "--out results/cmaes/"
                                         "wave-K3-noise-warm-sigma0.3_caseII-Pe30_300ev",
        command_source="docs/thermal.md"),
}
# the drive names of results/studies/thermal_cmaes_Pe30.json, for the thermal searches' score
THERMAL_DRIVES = {"wave-K3-noise_caseII-Pe30_300ev": "noisy_search",
                  "wave-K3-noise-warm-sigma0.3_caseII-Pe30_300ev": "noisy_search_warm"}

REPRODUCE = {
    name: dict(old=f"docs/reproduce_{name}", variant=f"{name} preset",
               command=f"micropump reproduce --preset {name} --out results/reproduce/{name}",
               command_source="docs/pumps.md")
    for name in ("paper", "reduced")}

# -- result files: benchmarks/ and studies/ -----------------------------------------------------
_VEC = "OPENBLAS_NUM_THREADS=1 python benchmarks/vector_env.py "
_AB = ("python benchmarks/ab.py --before BEFORE --rounds 3 --out results/benchmarks/{} -- "
       "vector_env.py --batches 1 32 --steps 8 --repeats 3")
_THERMAL = "micropump thermal flux "
_CASE_I = "python examples/case_I_long.py "
FILES = {
    "benchmarks/agreement.json": dict(
        command="python benchmarks/agreement.py --out results/benchmarks/agreement.json",
        command_source="docs/gradients.md", old=None),
    "benchmarks/gradient_cost.json": dict(
        command="python benchmarks/gradient_cost.py --cases II V gear --periods 1 --repeats 1 "
                "--out results/benchmarks/gradient_cost.json",
        command_source="docs/gradients.md", old=None),
    "benchmarks/gpu_cpu.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/gpu.py --batches 1 16 64 --steps 2 "
                "--repeats 3 --max-seconds 60 --profile II 16 "
                "--out results/benchmarks/gpu_cpu.json",
        command_source="docs/performance.md", old=None),
    "benchmarks/vector_env_benchmark.json": dict(
        command=_VEC + "--batches 1 8 32 64 --steps 8 --repeats 5 "
                       "--out results/benchmarks/vector_env_benchmark.json",
        command_source="docs/performance.md"),
    "benchmarks/vector_env_benchmark_caseV.json": dict(
        command=_VEC + "--cases V --batches 32 --steps 8 --repeats 5 "
                       "--out results/benchmarks/vector_env_benchmark_caseV.json",
        command_source="docs/performance.md"),
    "benchmarks/ab_fluid_layer_benchmark.json": dict(
        command=_AB.format("ab_fluid_layer_benchmark.json"),
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of the commit before the fluid layer's merge; the script "
             "and its arguments are recorded in the file"),
    "benchmarks/ab_one_core_benchmark.json": dict(
        command=_AB.format("ab_one_core_benchmark.json"),
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of the commit before the fluid and particle layers' "
             "merge; the script and its arguments are recorded in the file"),
    "benchmarks/ab_state_value_d8b99d4.json": dict(
        command="python benchmarks/ab.py --before BEFORE --rounds 7 --same-script "
                "--out results/benchmarks/ab_state_value_d8b99d4.json -- core_speed.py "
                "--parts single fluid --repeats 5",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of d8b99d4 (before the one core); AFTER: d20baa1"),
    "benchmarks/ab_state_value_c9ec9b5.json": dict(
        command="python benchmarks/ab.py --before BEFORE --rounds 5 --same-script "
                "--out results/benchmarks/ab_state_value_c9ec9b5.json -- core_speed.py "
                "--parts batch --repeats 5",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of c9ec9b5; AFTER: d20baa1"),
    "benchmarks/ab_kernels_d8b99d4.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_kernels_d8b99d4.json -- "
                "core_speed.py --parts single fluid",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of d8b99d4 (before the one core); AFTER: 886340d "
             "(the convection kernel in blocks, Kron3, the Schur inverse)"),
    "benchmarks/ab_kernels_c9ec9b5.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_kernels_c9ec9b5.json -- "
                "core_speed.py --parts batch",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of c9ec9b5; AFTER: 886340d"),
    "benchmarks/ab_value_6a0d00d.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_value_6a0d00d.json -- "
                "core_speed.py --parts single batch fluid",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of 6a0d00d; AFTER: a556232 (the state as a value)"),
    "benchmarks/ab_value_6a0d00d_final.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 7 "
                "--same-script --out results/benchmarks/ab_value_6a0d00d_final.json -- "
                "core_speed.py --parts single batch",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of 6a0d00d; AFTER: 2f33b21 (the pumps' state a value "
             "too)"),
    "benchmarks/ab_value_6a0d00d_control.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_value_6a0d00d_control.json -- "
                "core_speed.py --parts single batch",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of 6a0d00d; AFTER: 06fae22 (the control interval a "
             "function of the state too)"),
    "benchmarks/ab_value_d8b99d4.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_value_d8b99d4.json -- "
                "core_speed.py --parts single",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of d8b99d4 (before the one core); AFTER: 002e3d4 (the "
             "state a value at every level); a training ran on the other core"),
    "benchmarks/ab_value_c9ec9b5.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_value_c9ec9b5.json -- "
                "core_speed.py --parts batch",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of c9ec9b5; AFTER: 002e3d4"),
    "benchmarks/ab_value_6a0d00d_rerun.json": dict(
        command="OMP_NUM_THREADS=1 python benchmarks/ab.py --before BEFORE --rounds 5 "
                "--same-script --out results/benchmarks/ab_value_6a0d00d_rerun.json -- "
                "core_speed.py --parts batch fluid",
        command_source="docs/performance.md",
        note="BEFORE: a git worktree of 6a0d00d; AFTER: a556232; 5 more rounds of the "
             "batched env and the bare fluid step"),
    "benchmarks/bang_bang_caseII.json": dict(
        command="python benchmarks/bang_bang.py --env PeristalticPump-v0 --episodes 64 "
                "> results/benchmarks/bang_bang_caseII.json",
        command_source="docs/solver.md", note="the printed JSON, saved"),
    "benchmarks/bang_bang_gear.json": dict(
        command="python benchmarks/bang_bang.py --env GearPump-v0 --episodes 64 "
                "> results/benchmarks/bang_bang_gear.json",
        command_source="docs/solver.md", note="the printed JSON, saved"),
    "benchmarks/bang_bang_accuracy.json": dict(
        command="python benchmarks/bang_bang.py --accuracy --episodes 4 "
                "> results/benchmarks/bang_bang_accuracy.json",
        command_source="docs/solver.md", note="the printed JSON, saved"),
    "benchmarks/fluid_step_benchmark.json": dict(
        command="python benchmarks/fluid_step.py "
                "--out results/benchmarks/fluid_step_benchmark.json",
        command_source="docs/solver.md"),
    "benchmarks/fcm_benchmark.json": dict(
        command="python benchmarks/fcm.py --out results/benchmarks/fcm_benchmark.json",
        command_source="docs/fcm.md"),
    "benchmarks/env_step_benchmark.json": dict(
        command="python benchmarks/env_step.py --out results/benchmarks/env_step_benchmark.json",
        command_source="docs/pumps.md"),
    "benchmarks/thermal_benchmark.json": dict(
        command="OPENBLAS_NUM_THREADS=1 python benchmarks/thermal.py --fluid-steps 300 "
                "--out results/benchmarks/thermal_benchmark.json",
        command_source="docs/thermal.md"),
    "studies/case_I_long_paper.json": dict(
        variant="caseI, paper preset",
        command=_CASE_I + "--preset paper --out results/studies/case_I_long_paper.json",
        command_source="docs/pumps.md"),
    "studies/case_I_long_reduced.json": dict(
        variant="caseI, reduced preset",
        note="not documented: docs/ quotes no command for the reduced preset's file"),
    "studies/case_I_long_paper_P5441.json": dict(
        variant="caseI, paper preset, P 5441",
        command=_CASE_I + "--P 5440.909 --out results/studies/case_I_long_paper_P5441.json",
        command_source="docs/pumps.md"),
    **{f"studies/case_I_long_paper_Fc{fc}.json": dict(
        variant=f"caseI, paper preset, contact force {fc}",
        command=_CASE_I + f"--P 7566.81 --contact-force {fc} --periods 10 "
                          f"--out results/studies/case_I_long_paper_Fc{fc}.json",
        command_source="docs/pumps.md") for fc in (11350, 22700, 45400)},
    "studies/isolated_sphere.json": dict(
        command="python examples/isolated_sphere.py --out results/studies",
        command_source="docs/fcm.md"),
    "studies/rl_randomized_evaluation.json": dict(
        variant="caseII, randomized",
        note="assembled from the micropump evaluate commands it records (agents.*.command, "
             "docs/rl.md), with the paths before the move (old_path of each entry)"),
    "studies/rl_scores.json": dict(command="scores", command_source="docs/rl.md",
                                   note="the rl_runs/ folders it names were not shipped"),
    "studies/solver_verification.json": dict(
        command="python examples/solver_convergence.py --out results/studies --figures "
                "docs/figures",
        command_source="docs/solver.md"),
    **{f"studies/table1_{res}.json": dict(
        command=f"python examples/table1.py --resolution {res} --out results/studies "
                "--figures docs/figures",
        command_source="docs/fcm.md") for res in ("default", "fine")},
    "studies/table2_reduced.json": dict(
        command="python examples/table2.py --preset reduced --out results/studies",
        command_source="docs/pumps.md"),
    "studies/table2_sensitivity.json": dict(
        command="python examples/table2_sensitivity.py --mesh "
                "--out results/studies/table2_sensitivity.json",
        command_source="docs/pumps.md"),
    "studies/thermal_cmaes_Pe30.json": dict(
        variant="caseII, Pe 30",
        command=_THERMAL + "--case II --peclet 30 --seeds 16 --periods 4 --steps-per-period 384 "
                f"--drive deterministic_optimum={WAVE_K3} "
                "--drive noisy_search=results/cmaes/wave-K3-noise_caseII-Pe30_300ev/best.json "
                "--drive noisy_search_warm=results/cmaes/"
                "wave-K3-noise-warm-sigma0.3_caseII-Pe30_300ev/best.json "
                "--out results/studies/thermal_cmaes_Pe30.json",
        command_source="docs/thermal.md"),
    "studies/thermal_equipartition.json": dict(
        note="not a command: solvers.thermal.equipartition(steps=4000, seed=3), (seed=4, "
             "order=2, dt=0.1), (seed=5, order=2, dt=0.1, scheme='projection') (docs/thermal.md)"),
    "studies/thermal_flux_V.json": dict(
        variant="caseV, Pe inf-10",
        command=_THERMAL + f"--case V --peclet inf 300 100 30 10 --seeds 8 --periods 4 --drive "
                f"cmaes={WAVE_K3} --out results/studies/thermal_flux_V.json "
                "--plot docs/figures/thermal_flux_V.png",
        command_source="docs/thermal.md"),
    "studies/thermal_flux_II.json": dict(
        variant="caseII, Pe inf-10",
        command=_THERMAL + "--case II --peclet inf 300 100 30 10 --seeds 8 --periods 4 "
                f"--steps-per-period 384 --drive cmaes={WAVE_K3} "
                "--out results/studies/thermal_flux_II.json "
                "--plot docs/figures/thermal_flux_II.png",
        command_source="docs/thermal.md"),
    "studies/thermal_flux_II_Pe10.json": dict(
        variant="caseII, Pe 10",
        command=_THERMAL + "--case II --peclet 10 --seeds 8 --periods 4 --steps-per-period 768 "
                f"--drive cmaes={WAVE_K3} --out results/studies/thermal_flux_II_Pe10.json",
        command_source="docs/thermal.md"),
    "studies/thermal_validation.json": dict(
        command="micropump validate thermal --json > results/studies/thermal_validation.json",
        command_source="docs/thermal.md", note="the printed JSON, saved"),
}


# -- the naming rule ----------------------------------------------------------------------------
def variant_of(env_id: str, env_kwargs: dict) -> str:
    """'caseII', 'caseV', 'gear', ...: the case (the peristaltic env's default: II), then
    '-paper' for the paper preset, '-randomized' with domain randomization, '-Pe30' with
    thermal noise."""
    kw = env_kwargs or {}
    out = "gear" if env_id.startswith("GearPump-") else f"case{kw.get('case', 'II')}"
    if kw.get("preset", "reduced") != "reduced":
        out += f"-{kw['preset']}"
    if kw.get("randomize"):
        out += "-randomized"
    if kw.get("peclet") is not None:
        out += f"-Pe{kw['peclet']:g}"
    return out


def rl_recipe_id(meta: dict) -> str:
    """The recipe part of an RL run's name: 'rllib-' for the RLlib backend, the algorithm,
    then '-builtin-<n>env' (no hyperparameter file recorded), '-residual' (a residual policy),
    '-gsde-std<log_std_init>' (gSDE exploration), '-nonorm' (no VecNormalize)."""
    hp = meta.get("hyperparams") or {}
    ak, pk = hp.get("algo_kwargs") or {}, hp.get("policy_kwargs") or {}
    out = ("rllib-" if meta.get("backend") == "rllib" else "") + meta["algo"]
    if not hp:
        out += f"-builtin-{meta['n_envs']}env"
    if meta.get("residual"):
        out += "-residual"
    if ak.get("use_sde"):
        out += f"-gsde-std{pk.get('log_std_init', 0):g}"
    if hp and hp.get("normalize") in (None, False):
        out += "-nonorm"
    return out


def rl_name(meta: dict) -> str:
    """<recipe>_<variant>_<steps // 1000>k_s<seed>, e.g. ppo-gsde-std-2_caseII_65k_s0."""
    return (f"{rl_recipe_id(meta)}_{variant_of(meta['env_id'], meta.get('env_kwargs'))}"
            f"_{meta['steps'] // 1000}k_s{meta['seed']}")


def renamed(text: str) -> str:
    """``text`` with every docs/ path of a moved result replaced by its results/ path."""
    old_new = {v: f"results/rl/{k}" for k, v in RL_OLD.items()}
    old_new.update({v: f"results/rl/{k}_evaluation.json"
                    for k, v in ((k, f"{v}_evaluation.json") for k, v in RL_OLD.items())})
    old_new.update({d["old"]: f"results/cmaes/{k}" for k, d in CMAES.items()})
    old_new.update({d["old"]: f"results/reproduce/{k}" for k, d in REPRODUCE.items()})
    old_new.update({"docs/" + Path(k).name: f"results/{k}" for k in FILES})
    pattern = "|".join(re.escape(k) for k in sorted(old_new, key=len, reverse=True))
    return re.sub(f"(?:{pattern})(?![A-Za-z0-9_])", lambda m: old_new[m.group(0)], text)


# -- entries ------------------------------------------------------------------------------------
def _entry(**kw) -> dict:
    return {k: kw.get(k) for k in FIELDS}


def _load(path: Path):
    with open(path) as f:
        return json.load(f)


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def rl_recipe(meta: dict, rid: str) -> dict:
    hp = meta.get("hyperparams") or {}
    ak, pk = hp.get("algo_kwargs") or {}, hp.get("policy_kwargs") or {}
    if not hp:
        file, settings = None, {"n_envs": meta["n_envs"], "vec_env": "subproc"}
    else:
        base = ("ppo_residual" if meta.get("residual") else
                "ppo_sde" if ak.get("use_sde") and meta["algo"] == "ppo" else meta["algo"])
        file = f"agents/hyperparams/{base}.yml"
        norm = hp.get("normalize") is not None and meta.get("backend") != "rllib"
        settings = {"n_envs": hp.get("n_envs"), "normalize": norm,
                    "use_sde": bool(ak.get("use_sde")), "log_std_init": pk.get("log_std_init"),
                    "net_arch": pk.get("net_arch")}
        if meta.get("residual"):
            settings["residual"] = renamed(meta["residual"]["path"])
    return {"id": rid, "hyperparams": file, "settings": settings, "note": RL_NOTES.get(rid)}


def rl_command(meta: dict, name: str, path: str) -> tuple[str, str | None]:
    """The training's command (docs/rl.md's, with this run's seed and steps) and a note on
    how it was continued, if it was."""
    kw = {k: v for k, v in (meta.get("env_kwargs") or {}).items() if k not in ("case", "preset")}
    if not meta.get("hyperparams"):  # docs/agents.md
        return (f"micropump train {meta['algo']} --env {meta['env_id']} --steps {meta['steps']} "
                f"--n-envs {meta['n_envs']} --out {path}"), None
    parts = ["micropump", "train", meta["algo"]]
    if meta["env_id"] != DEFAULT_ENV_ID:  # the env `micropump train` makes unless told
        parts += ["--env", meta["env_id"]]
    if meta.get("backend") == "rllib":
        parts += ["--backend", "rllib"]
    hp = rl_recipe(meta, "")["hyperparams"]
    parts += ["--hyperparams", "default" if hp.endswith(f"/{meta['algo']}.yml") else hp]
    if (meta.get("env_kwargs") or {}).get("case", "II") != "II":
        parts += ["--case", meta["env_kwargs"]["case"]]
    if kw:
        parts += ["--env-kwargs", shlex.quote(json.dumps(kw))]
    if meta.get("residual"):
        parts += ["--residual", renamed(meta["residual"]["path"])]
    first = RL_EXTENDED.get(name, meta["steps"])
    parts += ["--seed", str(meta["seed"]), "--steps", str(first), "--out", path]
    command, note = " ".join(parts), None
    if name in RL_EXTENDED:
        command += f" && micropump train {meta['algo']} --resume {path} --steps {meta['steps']}"
        if name.startswith("ppo-gsde-std-2_caseII_65k"):
            note = ("continued on a copy of the 32,768-step folder "
                    "(results/rl/ppo-gsde-std-2_caseII_32k_s0 is that copy, for seed 0)")
    elif meta.get("resumed_from"):
        note = (f"interrupted and continued with micropump train {meta['algo']} --resume "
                f"{path} at steps {', '.join(map(str, meta['resumed_from']))} "
                "(meta.json resumed_from)")
    return command, note


def rl_entry(folder: Path) -> dict:
    meta = _load(folder / "meta.json")
    name, path = folder.name, _rel(folder)
    rid = rl_recipe_id(meta)
    ev = folder.parent / f"{name}_evaluation.json"
    if ev.exists():
        res = _load(ev)
        score = res["over_baseline"]
        source = (f"over_baseline of {_rel(ev)} ({res['episodes']} episodes, seeds "
                  f"{res['seeds'][0]}-{res['seeds'][-1]}, deterministic actions)")
    else:
        score, source = RL_SCORES.get(name, (None, None))
    command, note = rl_command(meta, name, path)
    return _entry(name=name, path=path, kind="rl", env_id=meta["env_id"],
                  variant=variant_of(meta["env_id"], meta.get("env_kwargs")), algo=meta["algo"],
                  backend=meta.get("backend", "sb3"), recipe=rl_recipe(meta, rid),
                  seeds=[meta["seed"]], steps=meta["steps"], score=score, score_source=source,
                  evaluation=_rel(ev) if ev.exists() else None, command=command,
                  command_source=RL_COMMAND_SOURCE.get(name, "docs/rl.md"), note=note,
                  old_path=RL_OLD.get(name))


def cmaes_entry(folder: Path) -> dict:
    name, path = folder.name, _rel(folder)
    d = CMAES[name]
    best = _load(folder / "best.json")
    score, source = d["score"], d.get("score_source")
    if score == "thermal":  # the 16-seed comparison at Pe 30 the docs quote
        rows = _load(HERE / "studies" / "thermal_cmaes_Pe30.json")["rows"]
        mean = {r["drive"]: r["mean"] for r in rows}
        score = mean[THERMAL_DRIVES[name]] / mean["wave"]
        source = ("flux over the paper's wave on 16 seeded episodes at Pe 30, "
                  "results/studies/thermal_cmaes_Pe30.json (docs/thermal.md)")
    recipe = {"id": name.split("_")[0], **d["recipe"]}
    return _entry(name=name, path=path, kind="cmaes", env_id=d["env_id"],
                  variant=name.split("_")[1], algo="cmaes", backend="pycma", recipe=recipe,
                  seeds=d.get("seeds"), steps=best["evaluations"], score=score,
                  score_source=source, command=d.get("command"),
                  command_source=d.get("command_source"), note=d.get("note"), old_path=d["old"])


def gradient_entry(folder: Path) -> dict:
    """A gradient drive search (agents/gradient_search.py): its best.json records the rest."""
    best = _load(folder / "best.json")
    cfg = best["config"]
    kw = shlex.quote(json.dumps(cfg["env_kwargs"]))
    command = (f"micropump optimize gradient --env {cfg['env']} --env-kwargs {kw} "
               f"--K {cfg['K']} --budget {best['evaluations']} --out {_rel(folder)}")
    score = best["reported_evaluation"]["Q_over_a3omega"] / best["baseline_Q_over_a3omega"]
    return _entry(name=folder.name, path=_rel(folder), kind="gradient", env_id=cfg["env"],
                  variant=variant_of(cfg["env"], cfg["env_kwargs"]), algo="gradient",
                  backend="torch", recipe={"id": folder.name.split("_")[0],
                                           "space": cfg["space"], "K": cfg["K"],
                                           "method": best["method"]},
                  steps=best["evaluations"], score=round(score, 3),
                  score_source="best.json (reported_evaluation over baseline_Q_over_a3omega)",
                  command=command, command_source="docs/gradients.md")


def open_loop_entry(folder: Path) -> dict:
    """Open-loop control (agents/open_loop.py): its actions.json records the rest."""
    res = _load(folder / "actions.json")
    kw = shlex.quote(json.dumps(res["env_kwargs"]))
    initial = "" if res["initial"] == "wave" else f" --initial {res['initial']}"
    command = (f"micropump optimize open-loop --env {res['env']} --env-kwargs {kw} "
               f"--intervals {res['intervals']} --budget {res['evaluations']}{initial} "
               f"--out {_rel(folder)}")
    return _entry(name=folder.name, path=_rel(folder), kind="open_loop", env_id=res["env"],
                  variant=variant_of(res["env"], res["env_kwargs"]), algo="open-loop",
                  backend="torch", recipe={"id": folder.name.split("_")[0],
                                           "initial": res["initial"], "method": "L-BFGS-B"},
                  seeds=[res["seed"]], steps=res["evaluations"],
                  score=round(res["over_baseline"], 3),
                  score_source="actions.json (episode return over the paper's wave's)",
                  command=command, command_source="docs/gradients.md")


def apg_entry(folder: Path) -> dict:
    """A policy trained through the simulator (agents/apg.py): its meta.json records the
    rest; the score is its final evaluation over the paper's drive (numpy env)."""
    m = _load(folder / "meta.json")
    kw = dict(m["env_kwargs"])
    case = kw.pop("case", None)
    command = (f"micropump train apg --env {m['env_id']}"
               + (f" --case {case}" if case else "")
               + (f" --env-kwargs {shlex.quote(json.dumps(kw))}" if kw else "")
               + f" --steps {m['steps']} --num-envs {m['num_envs']} --horizon {m['horizon']}"
               + (f" --eval-freq {m['eval_freq']}" if m.get("eval_freq") else "")
               + f" --seed {m['seed']} --out {_rel(folder)}")
    final = m.get("final_eval") or {}
    score = final.get("over_baseline")
    return _entry(name=folder.name, path=_rel(folder), kind="apg", env_id=m["env_id"],
                  variant=variant_of(m["env_id"], m["env_kwargs"]), algo="apg",
                  backend="torch", recipe={"id": folder.name.split("_")[0],
                                           "horizon": m["horizon"], "lr": m["lr"],
                                           "hidden": m["hidden"]},
                  seeds=[m["seed"]], steps=m.get("steps_done"),
                  score=None if score is None else round(score, 3),
                  score_source="meta.json final_eval (mean return over the paper's drive's)",
                  command=command, command_source="docs/gradients.md")


def reproduce_entry(folder: Path) -> dict:
    d = REPRODUCE[folder.name]
    return _entry(name=folder.name, path=_rel(folder), kind="reproduce",
                  variant=d["variant"], command=d["command"],
                  command_source=d["command_source"], old_path=d["old"])


def file_entry(path: Path, kind: str) -> dict:
    key = path.relative_to(HERE).as_posix()
    d = FILES[key]
    command = d.get("command")
    if command == "scores":  # the command the file records, with the new paths
        command = renamed(_load(path)["command"])
    return _entry(name=path.stem, path=_rel(path), kind=kind, variant=d.get("variant"),
                  command=command, command_source=d.get("command_source"), note=d.get("note"),
                  old_path=d.get("old", f"docs/{path.name}"))


def build(results: Path = HERE) -> list[dict]:
    """The manifest's entries, from the folders and files under ``results``."""
    out = []
    for sub, (kind, what) in KINDS.items():
        base = results / sub
        if not base.is_dir():
            continue
        for p in sorted(base.iterdir()):
            if kind == "open_loop" and not (p / "actions.json").exists():
                continue  # a run in progress: it writes actions.json when it finishes
            if what == "folder" and p.is_dir():
                out.append({"rl": rl_entry, "cmaes": cmaes_entry, "gradient": gradient_entry,
                            "open_loop": open_loop_entry, "apg": apg_entry,
                            "reproduce": reproduce_entry}[kind](p))
            elif what == "file" and p.suffix == ".json":
                out.append(file_entry(p, kind))
    return out


def dumps(entries: list[dict]) -> str:
    return json.dumps(entries, indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(HERE / "manifest.json"),
                    help="the manifest to write (default: results/manifest.json)")
    ap.add_argument("--check", action="store_true",
                    help="write nothing; exit 1 if --out differs from what would be written")
    args = ap.parse_args(argv)
    text = dumps(build())
    if args.check:
        try:
            same = Path(args.out).read_text() == text
        except OSError:
            same = False
        print(f"{args.out}: {'up to date' if same else 'out of date'}")
        return 0 if same else 1
    sys.path.insert(0, str(ROOT))
    from solvers.io import replace_atomic

    replace_atomic(args.out, lambda tmp: Path(tmp).write_text(text))
    print(f"{args.out}: {len(text.splitlines())} lines")
    return 0


if __name__ == "__main__":
    sys.exit(main())
