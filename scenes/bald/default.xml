<!-- The bald stage: the texture remover (fit the shared FLAME UV texture on skin pixels of the
     360-degree static capture and the first frame), proxy render + Poisson blend per frame.
     Run: physhead-mi bald scenes/bald/default.xml -D capture=DIR with the out option;
     quick: -D iterations=50 -D texres=256. Every key: docs/bald.md. -->
<scene version="3.0.0">
    <default name="capture" value=""/>
    <default name="iterations" value="0"/>
    <default name="texres" value="512"/>
    <default name="res" value="0"/>
    <default name="spp" value="1"/>
    <default name="seed" value="0"/>
    <default name="lr" value="0.002"/>
    <default name="smoothness" value="1e-2"/>

    <bald>
        <string name="capture" value="$capture"/>
        <remover type="texture"/>
        <texture>
            <integer name="resolution" value="$texres"/>
            <string name="method" value="adam"/>
            <integer name="iterations" value="$iterations"/>
            <float name="lr" value="$lr"/>
            <string name="loss" value="l2"/>
            <float name="smoothness" value="$smoothness"/>
            <float name="sigma" value="2.0"/>
            <integer name="views_per_step" value="4"/>
            <integer name="res" value="$res"/>
            <integer name="spp" value="$spp"/>
            <integer name="seed" value="$seed"/>
            <integer name="skin_dilate" value="0"/>
        </texture>
        <selection>
            <float name="threshold" value="3.5"/>
        </selection>
        <blend>
            <integer name="dilate" value="0"/>
            <integer name="spp" value="16"/>
        </blend>
    </bald>
</scene>
