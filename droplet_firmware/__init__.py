"""What the Droplet's 2013 firmware (cu-droplet 264557f) computes, in the AVR's arithmetic.

One room shared by the emulator and the host: `firmware_sim` prints what this computes,
and `analysis.estimators.firmware2013` estimates with it, so the two agree bit for bit.
It depends on numpy only and imports nothing else of the project.

- `range_algorithms`: ``Range_Algorithms.c``'s ``use_rnb_data`` (`run`), the shipped model
  functions (`SHIPPED`), the angle wrap and the degrees a result line prints.
"""
