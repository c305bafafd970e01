"""The kitchen: a Jaco cooks and a Baxter serves, in robosuite/MuJoCo (``cook_serve-v0``).

The environment's documentation page is `tltl_bench.envs.kitchen.cook_serve`. Modules: `layout`
(geometry and timing), `state` (the named world state), `predicates` (the predicate library, torch
only), `scene` (the robosuite scene), `world` (the `BatchedWorld` with the modelling rules), `calibrate`
(fits the shield's linear end-effector model).
"""
