<!-- The bald stage with the command remover: OpenCV inpainting run as an external program per
     view (physhead_mi/bald/examples/cv_inpaint.py); the rest as default.xml (docs/bald.md). -->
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
        <!-- an external program per view: OpenCV inpainting of the hair mask (an example of
             the command mechanism; a VLM image editor would sit here) -->
        <remover type="command">
            <string name="arg" value="{python}"/>
            <string name="arg" value="-m"/>
            <string name="arg" value="physhead_mi.bald.examples.cv_inpaint"/>
            <string name="arg" value="{image}"/>
            <string name="arg" value="{hair_mask}"/>
            <string name="arg" value="{output}"/>
            <float name="timeout" value="120"/>
        </remover>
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
