import dataclasses, json, sys
from eirm_jax import mpc_cbf
from eirm_jax.evaluate import EvalConfig, run_evaluation
cfg = dataclasses.replace(mpc_cbf.MPCCBFConfig(), route=False)
for scene in sys.argv[1].split(","):
    ec = EvalConfig(controller="mpc_cbf", scenes=scene, noise="level0,level1,level2", episodes=20,
                    camera="64x80", out=f"/tmp/mazecal/{scene}_noroute.jsonl")
    rows = run_evaluation(ec, controller_config=cfg)
    for r in rows:
        print(scene, r["noise"], {k: r[k] for k in r if k in ("success_rate", "collision_rate", "avg_velocity", "SR", "CR")}, flush=True)
