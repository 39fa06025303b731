within CDRLOA;
model Vessel "3-DOF underactuated surface vessel, CyberShip II, parameter Set B (paper eqs. 1-11)"
  // Mass and inertia (rigid body M_RB and added mass M_A, eq. 3).
  parameter Real m(unit = "kg") = 23.8 "Vessel mass";
  parameter Real Iz(unit = "kg.m2") = 1.76 "Moment of inertia about the z axis";
  parameter Real xg(unit = "m") = 0.046 "Longitudinal position of the centre of gravity";
  parameter Real X_udot(unit = "kg") = -2 "Added mass in surge, X_udot";
  parameter Real Y_vdot(unit = "kg") = -10 "Added mass in sway, Y_vdot";
  parameter Real Y_rdot(unit = "kg.m") = 0 "Added mass sway-yaw coupling, Y_rdot";
  parameter Real N_vdot(unit = "kg.m") = 0 "Added mass yaw-sway coupling, N_vdot";
  parameter Real N_rdot(unit = "kg.m2") = -1 "Added inertia in yaw, N_rdot";
  // Hydrodynamic damping derivatives (eq. 8).
  parameter Real X_u(unit = "kg/s") = -0.7225 "Linear surge damping, X_u";
  parameter Real X_absu_u(unit = "kg/m") = -1.3274 "Quadratic surge damping, X_|u|u";
  parameter Real X_uuu(unit = "kg.s/m2") = -5.8664 "Cubic surge damping, X_uuu";
  parameter Real Y_v(unit = "kg/s") = -0.8612 "Linear sway damping, Y_v";
  parameter Real Y_absv_v(unit = "kg/m") = -36.2823 "Quadratic sway damping, Y_|v|v";
  parameter Real Y_absr_v(unit = "kg") = -0.805 "Sway damping from |r|v, Y_|r|v";
  parameter Real Y_r(unit = "kg.m/s") = 0.1079 "Linear sway damping from yaw rate, Y_r";
  parameter Real Y_absv_r(unit = "kg") = -0.845 "Sway damping from |v|r, Y_|v|r";
  parameter Real Y_absr_r(unit = "kg.m") = -3.45 "Sway damping from |r|r, Y_|r|r";
  parameter Real N_v(unit = "kg.m/s") = 0.1052 "Linear yaw damping from sway, N_v";
  parameter Real N_absv_v(unit = "kg") = 5.0437 "Yaw damping from |v|v, N_|v|v";
  parameter Real N_absr_v(unit = "kg.m") = 0.13 "Yaw damping from |r|v, N_|r|v";
  parameter Real N_r(unit = "kg.m2/s") = -1.9 "Linear yaw damping, N_r";
  parameter Real N_absv_r(unit = "kg.m") = 0.08 "Yaw damping from |v|r, N_|v|r";
  parameter Real N_absr_r(unit = "kg.m2") = -0.75 "Quadratic yaw damping, N_|r|r";
  parameter Real disturbance_gain = 1.0
    "Scale of the environmental disturbance tau_w of eq. 11 (0 = off, 1 = paper)";
  // Initial state.
  parameter Real x_start(unit = "m") = 0 "Initial north position";
  parameter Real y_start(unit = "m") = 0 "Initial east position";
  parameter Real psi_start(unit = "rad") = 0 "Initial heading";
  parameter Real u_start(unit = "m/s") = 0 "Initial surge velocity";
  parameter Real v_start(unit = "m/s") = 0 "Initial sway velocity";
  parameter Real r_start(unit = "rad/s") = 0 "Initial yaw rate";

  // Control input tau = [tau_u, 0, tau_r] (eq. 9): no sway actuator, hence underactuated.
  input Real tau_u(unit = "N") "Surge force";
  input Real tau_r(unit = "N.m") "Yaw moment";

  // Position eta = [x, y, psi] (earth-fixed) and velocity nu = [u, v, r] (body-fixed).
  output Real x(unit = "m", start = x_start, fixed = true) "North position";
  output Real y(unit = "m", start = y_start, fixed = true) "East position";
  output Real psi(unit = "rad", start = psi_start, fixed = true) "Heading";
  output Real u(unit = "m/s", start = u_start, fixed = true) "Surge velocity";
  output Real v(unit = "m/s", start = v_start, fixed = true) "Sway velocity";
  output Real r(unit = "rad/s", start = r_start, fixed = true) "Yaw rate";

  // Entries of M = M_RB + M_A (eq. 3); M is symmetric when Y_rdot = N_vdot.
  final parameter Real m11(unit = "kg") = m - X_udot "M(1,1)";
  final parameter Real m22(unit = "kg") = m - Y_vdot "M(2,2)";
  final parameter Real m23(unit = "kg.m") = m*xg - Y_rdot "M(2,3)";
  final parameter Real m32(unit = "kg.m") = m*xg - N_vdot "M(3,2)";
  final parameter Real m33(unit = "kg.m2") = Iz - N_rdot "M(3,3)";

  // Coriolis and centripetal matrix C(nu) = C_RB + C_A (eqs. 4-6), skew-symmetric.
  Real c13(unit = "kg.m/s") "C(1,3) = -C(3,1)";
  Real c23(unit = "kg.m/s") "C(2,3) = -C(3,2)";
  // Nonlinear damping matrix D(nu) (eqs. 7-8).
  Real d11(unit = "kg/s") "D(1,1)";
  Real d22(unit = "kg/s") "D(2,2)";
  Real d23(unit = "kg.m/s") "D(2,3)";
  Real d32(unit = "kg.m/s") "D(3,2)";
  Real d33(unit = "kg.m2/s") "D(3,3)";
  // Environmental disturbance tau_w (eqs. 10-11), unscaled.
  Real tw_u(unit = "N") "Surge disturbance force";
  Real tw_v(unit = "N") "Sway disturbance force";
  Real tw_r(unit = "N.m") "Yaw disturbance moment";
equation
  // eqs. 4-6
  c13 = -m22*v - m23*r;
  c23 = m11*u;
  // eq. 8
  d11 = -X_u - X_absu_u*abs(u) - X_uuu*u^2;
  d22 = -Y_v - Y_absv_v*abs(v) - Y_absr_v*abs(r);
  d23 = -Y_r - Y_absv_r*abs(v) - Y_absr_r*abs(r);
  d32 = -N_v - N_absv_v*abs(v) - N_absr_v*abs(r);
  d33 = -N_r - N_absv_r*abs(v) - N_absr_r*abs(r);
  // eq. 11
  tw_u = -2*cos(0.5*time)*cos(time) + 0.3*cos(0.5*time)*sin(0.5*time) - 3;
  tw_v = 0.01*sin(0.1*time);
  tw_r = 0.6*sin(1.1*time)*cos(0.3*time);
  // eq. 1, kinetics: M der(nu) = tau - C(nu) nu - D(nu) nu + tau_w (unmodelled g(nu) = 0)
  m11*der(u) = tau_u - c13*r - d11*u + disturbance_gain*tw_u;
  m22*der(v) + m23*der(r) = -c23*r - (d22*v + d23*r) + disturbance_gain*tw_v;
  m32*der(v) + m33*der(r) = tau_r + c13*u + c23*v - (d32*v + d33*r) + disturbance_gain*tw_r;
  // eq. 1, kinematics: der(eta) = R(psi) nu (eq. 2)
  der(x) = u*cos(psi) - v*sin(psi);
  der(y) = u*sin(psi) + v*cos(psi);
  der(psi) = r;
  annotation (Documentation(info = "<html>
<p>Horizontal-plane model of the CyberShip II model ship, as written in section 2.1 of the
CDRLOA paper:</p>
<pre>
  der(eta) = R(psi) nu                                  (1), (2)
  M der(nu) = tau - C(nu) nu - D(nu) nu - g(nu) + tau_w (1)
</pre>
<ul>
<li>M = M_RB + M_A: eq. (3). With Y_rdot = N_vdot it is symmetric, as the paper states.</li>
<li>C(nu) = C_RB(nu) + C_A(nu): eqs. (4)-(6), with c13 = -m22 v - m23 r and c23 = m11 u.</li>
<li>D(nu): eqs. (7)-(8).</li>
<li>tau = [tau_u, 0, tau_r]: eq. (9). The sway force is not actuated.</li>
<li>tau_w: eqs. (10)-(11), scaled by <code>disturbance_gain</code> (the paper uses 1).</li>
<li>The unmodelled dynamics g(nu) are taken as zero.</li>
</ul>
<p>The paper takes its model parameters from its ref. [27] without listing them. The defaults
here (\"Set B\") are the project's choice and are shared with the C plant FMU
(<code>fmu_build/</code>), which must implement exactly these equations.
<a href=\"modelica://CDRLOA.VesselSetA\">VesselSetA</a> has the alternative damping set of
Skjetne et al. (2004).</p>
</html>"));
end Vessel;
