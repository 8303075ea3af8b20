# The paper's water-pumping example (Sec. 4.2): N = 4 pumps share the flow, continuous input
# (armature current), sigma taking 4, 3 and 2. The paper fixes N and w; chosen here:
#  - Ts = 10 ms, M = 100 (a 1 s supervisor), 15 s in all;
#  - k_fb: Theorem 1 (eq. 33) on the ring (max d_i = 2) needs k_fb < 1 / (2 * 200) = 0.0025;
#    k_fb = 0.002 uses 80 % of it;
#  - per-pump flow references of 10, 14 and 12 L/s and pumps starting at 0..15 L/s.
system:
  name: pumps
  N: 4
  Ts: 0.01          # s
  M: 100
  steps: 1500
plant:
  kind: pump
  w: 200.0          # pump constant, the paper's w = 0.2e3
control:
  k_fb: 0.002
  quantised: false
  topology: ring
  scheduler: paper
initial:
  x: [0.0, 4.0, 8.0, 15.0]        # L/s, pump flows Q_i(0)
supervisor:
  profile:
    - {m: 0, sigma: 4, x_L: 10.0}
    - {m: 5, sigma: 3, x_L: 14.0}
    - {m: 10, sigma: 2, x_L: 12.0}
