"""Prior-method baselines in the hybrid framework (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache comparison"):
SP-VLA action extrapolation (`sp_vla`) and standalone RT-Cache retrieval (`rt_cache`)."""
