within CDRLOA.Tests;
model ConstantThrust "Vessel under constant surge force and yaw moment"
  parameter Real thrust_u(unit = "N") = 10 "Constant surge force tau_u";
  parameter Real thrust_r(unit = "N.m") = 0 "Constant yaw moment tau_r";
  parameter Real gain = 1.0 "Disturbance gain (0 = off, 1 = paper eq. 11)";
  parameter Real x0(unit = "m") = 0 "Initial north position";
  parameter Real y0(unit = "m") = 0 "Initial east position";
  parameter Real psi0(unit = "rad") = 0 "Initial heading";
  parameter Real u0(unit = "m/s") = 0 "Initial surge velocity";
  parameter Real v0(unit = "m/s") = 0 "Initial sway velocity";
  parameter Real r0(unit = "rad/s") = 0 "Initial yaw rate";
  CDRLOA.Vessel vessel(
    disturbance_gain = gain,
    x_start = x0,
    y_start = y0,
    psi_start = psi0,
    u_start = u0,
    v_start = v0,
    r_start = r0) "Plant with Set B parameters";
equation
  vessel.tau_u = thrust_u;
  vessel.tau_r = thrust_r;
  annotation (
    experiment(StopTime = 20, Interval = 0.1, Tolerance = 1e-10),
    Documentation(info = "<html>
<p>Holds tau_u and tau_r of <a href=\"modelica://CDRLOA.Vessel\">Vessel</a> at parameter values,
so that a run is fully set by parameters (thrusts, disturbance gain, initial state). Used by
<code>tests/modelica_reference.py</code> as the reference for the C plant FMU.</p>
</html>"));
end ConstantThrust;
