within CDRLOA;
package Tests "Simulation wrappers that bind the vessel inputs to parameters"
  annotation (Documentation(info = "<html>
<p>Some tools (e.g. rumoca) cannot drive top-level inputs with time-varying signals. These
wrappers hold the inputs constant through parameters, which can be overridden per run.</p>
</html>"));
end Tests;
