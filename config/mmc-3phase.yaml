# A three-phase MMC: six arms (a, b, c legs; upper and lower), each its own CAN bus and
# gateway, one supervisor doing nearest-level modulation of every arm over Zenoh through a
# router (thmas-hil run starts it all). Per arm:
#  - N = 6 full-bridge modules of 100 V (V_dc = 600 V, x_L = V_dc / N = 100 V by eq. 29);
#  - the arm current i_arm = I_dc / 3 +- i_ac / 2 = 20 A +- 40 A sin(2 pi 50 t + phase): the
#    plant's i_arm and i_ac, the phase the leg's (+ 180 degrees for the lower arm);
#  - Ts = 2.5 us as the single-arm example; |w(k)| <= 60 * 6 * 2.5e-6 / 0.4e-3 = 2.25 V, so
#    Theorem 1 (eq. 33) on the ring (max d_i = 2) allows k_fb < 0.22: k_fb = 0.2;
#  - M = 40: a 100 us supervisor period, 200 modulation decisions per 20 ms cycle; V_ac = 250 V
#    peak (modulation index 0.83), so sigma_arm(m) sweeps 1..6 each cycle;
#  - K = 8000 steps: one AC cycle.
system:
  name: mmc3
  N: 6
  Ts: 2.5e-6
  M: 40
  steps: 8000
plant:
  kind: mmc
  C: 0.4e-3
  i_arm: 20.0
  i_ac: 40.0
  f_ac: 50.0
control:
  k_fb: 0.2
  quantised: true
  topology: ring
  scheduler: paper
initial:
  x: [96.0, 98.5, 101.0, 103.5, 99.0, 102.0]
supervisor:
  policy: nlm
  nlm: {V_dc: 600.0, V_ac: 250.0}
  profile:
    - {m: 0, sigma: 3, v_C_sum_ref: 600.0}
arms:
  - {name: a-upper, leg: 0, side: upper}
  - {name: a-lower, leg: 0, side: lower}
  - {name: b-upper, leg: -120, side: upper}
  - {name: b-lower, leg: -120, side: lower}
  - {name: c-upper, leg: 120, side: upper}
  - {name: c-lower, leg: 120, side: lower}
