"""Monte-Carlo evaluation of the rate controllers against the SITL plant (the paper's Table 1, Figure 4)."""
