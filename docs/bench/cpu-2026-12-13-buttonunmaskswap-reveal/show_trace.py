"""# host: print a trace pickle's steps t0..t1 (every k-th) for one seed:index: stage, executor phase, TCP,
grip, button depths, grasps, container and cube positions. Usage: show_trace.py T.pkl 7:4 55 100 2"""
import pickle, sys, numpy as np
d = pickle.load(open(sys.argv[1], "rb"))
key = tuple(int(x) for x in sys.argv[2].split(":"))
t0, t1 = int(sys.argv[3]), int(sys.argv[4])
every = int(sys.argv[5]) if len(sys.argv) > 5 else 1
tr = d["traces"][key]
C, Cu, Bt = d["slots"]["container"], d["slots"]["cube"], d["slots"]["button"]
n = len(tr["t"])
for j in range(n):
    t = int(tr["t"][j])
    if t < t0 or t > t1 or (t - t0) % every:
        continue
    cz = tr["obj_pos"][j][C]
    g = np.nonzero(tr["grasped"][j])[0].tolist()
    print(f"t={t:4d} st={int(tr['stage'][j])} tid={int(tr['tid'][j]):2d} ph={int(tr['phase'][j])} tcp={np.round(tr['tcp_pos'][j],3)} grip={tr['grip'][j]:.3f} "
          f"bd={np.round(tr['button_depth'][j],4)} grasp={g} "
          + " ".join(f"c{k}=({p[0]:.3f},{p[1]:.3f},{p[2]:.3f})" for k, p in enumerate(tr['obj_pos'][j][C]) if abs(p[0]) < 1.5)
          + " | " + " ".join(f"q{k}=({p[0]:.3f},{p[1]:.3f},{p[2]:.3f})" for k, p in enumerate(tr['obj_pos'][j][Cu])))
