within CDRLOA;
model VesselSetA "Vessel with the CyberShip II damping identified by Skjetne et al. (2004)"
  extends Vessel(
    X_u = -0.72253,
    X_absu_u = -1.32742,
    X_uuu = -5.86643,
    Y_v = -0.88965,
    Y_absv_v = -36.47287,
    Y_absr_v = -0.805,
    Y_r = -7.250,
    Y_absv_r = -0.845,
    Y_absr_r = -3.450,
    N_v = 0.03130,
    N_absv_v = 3.95645,
    N_absr_v = 0.130,
    N_r = -1.900,
    N_absv_r = 0.080,
    N_absr_r = -0.750);
  annotation (Documentation(info = "<html>
<p>Alternative parameter preset (\"Set A\"): the hydrodynamic damping derivatives of eq. (8) as
identified in R. Skjetne, &Oslash;. N. Smogeli, T. I. Fossen, <i>Nonlinear ship manoeuvering
model: identification and adaptive control with experiments for a model ship</i>, Modeling,
Identification and Control 25(1), 2004. Mass, inertia and added mass are those of
<a href=\"modelica://CDRLOA.Vessel\">Vessel</a>.</p>
</html>"));
end VesselSetA;
