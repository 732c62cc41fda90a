<!-- written by bench/sites/make_defs.py -->
<edges>
    <edge id="W_in" from="fW" to="C" numLanes="2" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="W_out" from="C" to="fW" numLanes="2" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="E_in" from="fE" to="C" numLanes="2" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="E_out" from="C" to="fE" numLanes="2" speed="13.9" sidewalkWidth="2.5"/>
    <edge id="S_in" from="fS" to="C" numLanes="2" speed="11.1" sidewalkWidth="2.5"/>
    <edge id="S_out" from="C" to="fS" numLanes="1" speed="11.1" sidewalkWidth="2.5"/>
</edges>
