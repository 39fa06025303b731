within;
package CDRLOA "3-DOF underactuated surface vessel (CyberShip II) of the CDRLOA paper"
  annotation (
    version = "0.1.0",
    Documentation(info = "<html>
<p>Vessel model of <i>Concise deep reinforcement learning obstacle avoidance for underactuated
unmanned marine vessels</i>, Neurocomputing (2018), doi:10.1016/j.neucom.2017.06.066,
section 2.1, eqs. (1)-(11). It is the reference for the C plant FMU in <code>fmu_build/</code>;
<code>tests/test_modelica_agreement.py</code> checks that both give the same trajectories.</p>
<ul>
<li><a href=\"modelica://CDRLOA.Vessel\">Vessel</a>: the plant with the project's default
parameter set (Set B).</li>
<li><a href=\"modelica://CDRLOA.VesselSetA\">VesselSetA</a>: the same plant with the damping
coefficients identified by Skjetne et al. (2004).</li>
<li><a href=\"modelica://CDRLOA.Tests\">Tests</a>: wrappers that bind the inputs to parameters so
tools without time-varying inputs can simulate the plant.</li>
</ul>
</html>"));
end CDRLOA;
