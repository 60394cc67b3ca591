<!-- A head shaking "no" (±30°, 1 Hz) with a procedural groom on the bundled head.
     Run: physhead-mi simulate scenes/sim/headshake.xml (options: frames, out folder; -D strands=N -D guides=N) -->
<scene version="3.0.0">
    <default name="frames" value="48"/>
    <default name="strands" value="3000"/>
    <default name="guides" value="300"/>

    <simulation type="xpbd">
        <float name="fps" value="24"/>
        <integer name="substeps" value="4"/>
        <integer name="iterations" value="3"/>
        <float name="relaxation" value="1.4"/>
        <integer name="frames" value="$frames"/>

        <head type="flame"/>
        <motion type="shake">
            <float name="amplitude" value="30"/>
            <float name="frequency" value="1.0"/>
        </motion>
        <groom type="procedural">
            <integer name="count" value="$strands"/>
            <integer name="points" value="16"/>
            <float name="length" value="0.16"/>
            <float name="waviness" value="0.003"/>
            <integer name="seed" value="7"/>
        </groom>
        <guides type="fps">
            <integer name="count" value="$guides"/>
            <integer name="k" value="10"/>
        </guides>

        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="bending"><float name="compliance" value="1e-3"/></effect>
        <effect type="shape">
            <float name="compliance" value="1e-4"/>
            <float name="extent" value="0.25"/>
        </effect>
        <effect type="damping"><float name="rate" value="1.0"/></effect>
        <effect type="drag"><float name="coefficient" value="0.3"/></effect>
        <effect type="collision">
            <float name="thickness" value="0.001"/>
            <float name="friction" value="0.2"/>
            <collider type="sdf"><integer name="resolution" value="64"/></collider>
        </effect>
        <effect type="body">
            <vector name="normal" value="0, 1, 0"/>
            <point name="point" value="0, -0.2, 0"/>
        </effect>
    </simulation>
</scene>
