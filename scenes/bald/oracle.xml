<!-- The bald stage with the oracle remover: the capture's ground-truth bald views (ablations
     and upper bounds only); the rest as default.xml (docs/bald.md). -->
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
        <!-- ablation / upper bound: the capture's ground-truth bald views -->
        <remover type="oracle"/>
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
