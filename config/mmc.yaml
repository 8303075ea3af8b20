# The paper's MMC example (Sec. 4.1): capacitor-voltage balancing of one converter arm with
# full-bridge submodules, quantised inputs n_i = sign(u_i) (eq. 30), sigma going 2 -> 1 at
# t = 7.4 ms. The paper fixes C, i and k_fb; the values it leaves unstated are chosen here:
#  - N = 4 modules of 100 V each (a low-voltage lab arm), so v_C_sum_ref = 400 V, x_L = 100 V;
#  - Ts: Theorem 1 (eq. 33) with k_fb = 0.2 on the ring (max d_i = 2) needs
#    w = i N Ts / C < 2.5 V, i.e. N Ts < 12.5 us; Ts = 2.5 us (a 400 kHz FPGA-rate modulator)
#    gives w = 80 * 4 * 2.5e-6 / 0.4e-3 = 2.0 V, a float32-exact quantisation step;
#  - M = 40 (a 100 kHz supervisor): p = C(4, 2) = 6 sets, so Phi(m) is traversed 6.7 times
#    per period (Remark 2 asks for several);
#  - initial voltages spread by -8.7..+9.5 V, and a reference step to 416 V at t = 3.7 ms to show
#    the piecewise-constant leader.
system:
  name: mmc
  N: 4
  Ts: 2.5e-6        # s
  M: 40             # lower-layer steps per supervisor period (eq. 11)
  steps: 4800       # 12 ms
plant:
  kind: mmc
  C: 0.4e-3         # F, module capacitance
  i_arm: 80.0       # A, arm current (constant, as in the paper)
control:
  k_fb: 0.2
  quantised: true
  topology: ring
  scheduler: paper
initial:
  x: [91.3, 96.7, 104.1, 109.5]   # V, module capacitor voltages x_i(0), off the 2 V lattice
supervisor:
  profile:
    - {m: 0, sigma: 2, v_C_sum_ref: 400.0}
    - {t: 3.7e-3, v_C_sum_ref: 416.0}
    - {t: 7.4e-3, sigma: 1}
