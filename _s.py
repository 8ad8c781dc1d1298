from femcapsule import Scene, solve
RED = Scene.default().replace(bending_modulus=2e-19)
print(RED.bending_modulus, RED.problem().kappa)
d = solve(RED, method="fe", analyse=False)
print(d.primary.bending, d.primary.internal_pressure_ratio, [e.bending is not None for e in d.solutions])
