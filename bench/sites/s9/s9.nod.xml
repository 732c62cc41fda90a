<!-- written by bench/sites/make_defs.py -->
<nodes>
    <node id="C" x="0.00" y="0.00" type="traffic_light" tl="C"/>
    <node id="fW" x="-200.00" y="0.00" type="priority"/>
    <node id="fE" x="200.00" y="0.00" type="priority"/>
    <node id="fS" x="-0.00" y="-200.00" type="priority"/>
</nodes>
