import re, sys, glob, numpy as np
rows = []
for d in sys.argv[1:]:
    t = open(f"{d}/law.log").read()
    kept = re.search(r"on 4 validation scenarios: (kept [^\n]*)", t).group(1)
    def ch(name):
        m = re.search(re.escape(name) + r" ([0-9.eE+-]+) -> ([0-9.eE+-]+)", t)
        a, b = float(m.group(1)), float(m.group(2)); return 100 * (b / a - 1)
    r = [ch("disturbance M_a"), ch("disturbance M_p"), ch("square J_e"), ch("disturbance chattering"), ch("square chattering")]
    rows.append(r)
    print(f"{d.split('/')[-1]:>7}: {kept[:60]:<60} M_a {r[0]:+.1f} M_p {r[1]:+.1f} sqJe {r[2]:+.1f} chat T2 {r[3]:+.1f} sq {r[4]:+.1f}")
r = np.array(rows); n = int(np.sum(np.abs(r[:, 0]) > 1e-9))
print(f"delivered {n} of {len(rows)}; means: M_a {r[:,0].mean():+.1f} M_p {r[:,1].mean():+.1f} sqJe {r[:,2].mean():+.1f} chat T2 {r[:,3].mean():+.1f} sq {r[:,4].mean():+.1f}")
