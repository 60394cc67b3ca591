<!-- Hair strands drawn as strand-bound Gaussians (one thin Gaussian per segment) with the
     gaussian_splat integrator. The strand file is a define:
     `physhead-mi render scenes/hair/strands_splat.xml -D strands=my_hair.data -D res=128`
     (docs/hair.md shows how to write a demo strand file). The shape keeps the id "hair", so its
     parameters are hair.data, hair.opacities and hair.sh_coeffs in mi.traverse. -->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="4"/>
    <default name="strands" value="strands.npz"/>
    <default name="strand_count" value="0"/>
    <default name="points" value="16"/>
    <default name="thickness" value="1e-4"/>
    <default name="frame" value="rmf"/>
    <default name="up" value="y"/>
    <default name="units" value="m"/>
    <default name="aovs" value="false"/>
    <default name="footprint" value="true"/>

    <integrator type="gaussian_splat">
        <boolean name="aovs" value="$aovs"/>
        <float name="min_transmittance" value="0.01"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="30"/>
        <transform name="to_world">
            <lookat origin="0, 0, 0.6" target="0, 0, 0" up="0, 1, 0"/>
        </transform>
        <!-- stratum centres: with the footprint filter matched to the box pixel filter (0.29 px)
             the filter alone anti-aliases the hair (docs/rendering.md, "Sampling with the filter") -->
        <sampler type="stratified">
            <integer name="sample_count" value="$spp"/>
            <boolean name="jitter" value="false"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <shape type="strand_hair" id="hair">
        <string name="filename" value="$strands"/>
        <string name="up" value="$up"/>
        <string name="units" value="$units"/>
        <integer name="strand_count" value="$strand_count"/>
        <integer name="points_per_strand" value="$points"/>
        <float name="thickness" value="$thickness"/>
        <string name="frame" value="$frame"/>
        <rgb name="color" value="0.35, 0.2, 0.1"/>
        <boolean name="footprint_filter" value="$footprint"/>
        <float name="footprint_scale" value="0.29"/>
        <float name="extent" value="2.5"/>
    </shape>
</scene>
