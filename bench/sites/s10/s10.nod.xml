<!-- written by bench/sites/make_defs.py -->
<nodes>
    <node id="C" x="0.00" y="0.00" type="traffic_light" tl="C"/>
    <node id="fN" x="0.00" y="220.00" type="priority"/>
    <node id="fE" x="220.00" y="0.00" type="priority"/>
    <node id="bE" x="65.00" y="0.00" type="priority"/>
    <node id="fS" x="-0.00" y="-220.00" type="priority"/>
    <node id="fW" x="-220.00" y="0.00" type="priority"/>
    <node id="bW" x="-65.00" y="0.00" type="priority"/>
</nodes>
