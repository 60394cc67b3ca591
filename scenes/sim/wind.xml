<!-- A still head in a gusty, turbulent side wind (3 m/s from the subject's right).
     Run: physhead-mi simulate scenes/sim/wind.xml (options: frames, out folder; -D strands=N -D guides=N) -->
<scene version="3.0.0">
    <default name="frames" value="48"/>
    <default name="strands" value="3000"/>
    <default name="guides" value="300"/>
    <default name="speed" value="3.0"/>

    <simulation type="xpbd">
        <float name="fps" value="24"/>
        <integer name="substeps" value="4"/>
        <integer name="iterations" value="3"/>
        <float name="relaxation" value="1.4"/>
        <integer name="frames" value="$frames"/>

        <head type="flame"/>
        <motion type="still"/>
        <groom type="procedural">
            <integer name="count" value="$strands"/>
            <integer name="points" value="16"/>
            <float name="length" value="0.2"/>
            <float name="curl_radius" value="0.002"/>
            <integer name="clumps" value="60"/>
            <float name="clumping" value="0.3"/>
            <integer name="seed" value="3"/>
        </groom>
        <guides type="fps">
            <integer name="count" value="$guides"/>
        </guides>

        <effect type="gravity"/>
        <effect type="stretch"/>
        <effect type="bending"><float name="compliance" value="2e-3"/></effect>
        <effect type="damping"><float name="rate" value="0.5"/></effect>
        <effect type="wind">
            <vector name="direction" value="1, 0, 0.3"/>
            <float name="speed" value="$speed"/>
            <float name="coupling" value="2.0"/>
            <float name="gust_amplitude" value="0.5"/>
            <float name="gust_frequency" value="0.7"/>
            <float name="turbulence" value="0.3"/>
            <float name="turbulence_scale" value="0.15"/>
        </effect>
        <effect type="collision">
            <collider type="sdf"/>
        </effect>
    </simulation>
</scene>
