<!-- written by bench/sites/make_defs.py -->
<edges>
    <edge id="N_up" from="fN" to="bN" numLanes="3" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="N_in" from="bN" to="C" numLanes="5" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="N_out" from="C" to="fN" numLanes="3" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="S_up" from="fS" to="bS" numLanes="3" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="S_in" from="bS" to="C" numLanes="5" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="S_out" from="C" to="fS" numLanes="3" speed="16.7" sidewalkWidth="2.5"/>
    <edge id="E_up" from="fE" to="bE" numLanes="3" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="E_in" from="bE" to="C" numLanes="5" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="E_out" from="C" to="fE" numLanes="3" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="W_up" from="fW" to="bW" numLanes="3" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="W_in" from="bW" to="C" numLanes="5" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="W_out" from="C" to="fW" numLanes="3" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="X_in" from="fX" to="C" numLanes="2" speed="11.1" sidewalkWidth="2.5"/>
    <edge id="X_out" from="C" to="fX" numLanes="2" speed="11.1" sidewalkWidth="2.5"/>
</edges>
