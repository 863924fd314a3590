"""``tfm-workstation demo``: the whole system on the simulated world, as separate processes."""
