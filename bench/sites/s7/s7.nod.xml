<!-- written by bench/sites/make_defs.py -->
<nodes>
    <node id="C" x="0.00" y="0.00" type="traffic_light" tl="C"/>
    <node id="fN" x="0.00" y="230.00" type="priority"/>
    <node id="bN" x="0.00" y="75.00" type="priority"/>
    <node id="fE" x="230.00" y="0.00" type="priority"/>
    <node id="bE" x="75.00" y="0.00" type="priority"/>
    <node id="fS" x="-0.00" y="-230.00" type="priority"/>
    <node id="bS" x="-0.00" y="-75.00" type="priority"/>
    <node id="fW" x="-230.00" y="0.00" type="priority"/>
    <node id="bW" x="-75.00" y="0.00" type="priority"/>
</nodes>
