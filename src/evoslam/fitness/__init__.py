"""The path fitness functions, together: the occupancy grid's Layer 1 and Layer 2
(:mod:`evoslam.fitness.grid`, thesis chapters 4–5) and LBGAOM's lines
(:mod:`evoslam.fitness.lines`, chapter 6)."""
