"""Research scripts: each measures a speed/accuracy trade and writes a table and a plot."""
