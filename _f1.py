import time
from femcapsule import Scene, solve
from femcapsule.parameters import parameter
from femcapsule.fe import bending_paths as bp
for kap in (2e-21, 2e-20):
    s = Scene.from_toml("examples/fig1_cell.toml").replace(bending_modulus=kap, contact_diameter=4.4)
    t=time.time()
    try:
        eq = solve(s, method="fe").primary
    except Exception as e:
        print(kap, "solve failed", e); continue
    print(kap, "solve", time.time()-t, eq.internal_pressure_ratio)
    t=time.time()
    fam = bp.follow(s, parameter("contact.diameter"), eq, (3.5, 4.4), direction=-1)
    print("follow", time.time()-t, len(fam.points), fam.regrades, [(e.kind, e.point.lam) for e in fam.events], [(e.kind, e.point.lam, e.note) for e in fam.ends])
