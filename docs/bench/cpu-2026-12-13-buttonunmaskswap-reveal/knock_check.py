"""# host: per episode of a trace pickle (trace_episodes.py), how far the containers moved in xy while the
second press ran (the reveal moves them only in z)."""
import pickle, sys, numpy as np
for fn in sys.argv[1:]:
    d = pickle.load(open(fn, "rb"))
    C = d["slots"]["container"]
    for r in d["recs"]:
        tr = d["traces"][(r["seed"], r["index"])]
        t = tr["t"]; pos = tr["obj_pos"][:, C]
        act = np.abs(pos[0, :, 0]) < 1.5
        # press completion ticks
        comp = [c["t"] for c in r["completed"]]
        # first step where any active container moved > 2 cm in xy from where it was at the press-B start,
        # before swaps could start (only reveal: xy should stay)
        i63 = np.searchsorted(t, r["decisions"][1]["tick"]) if len(r["decisions"]) > 1 else 0
        j_end = np.searchsorted(t, comp[1]) if len(comp) > 1 else len(t)
        disp = np.linalg.norm(pos[i63:j_end, act, :2] - pos[i63, act, :2], axis=-1).max() if j_end > i63 else 0
        print(fn.split('/')[-1], r["seed"], r["index"], r["difficulty"], r["status"], r["reason"], r["steps"], "pressB", comp[1] if len(comp)>1 else None,
              f"max container xy disp during pressB={disp:.3f}", "tcp z during transit", np.round(tr["tcp_pos"][i63:i63+30:10, 2], 3), "cont z", np.round(pos[i63, act, 2], 3))
