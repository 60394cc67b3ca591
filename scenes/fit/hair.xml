<?xml version="1.0" encoding="utf-8"?>
<!-- The hair layer: the SH colours of strand-bound Gaussians (one per segment, opacity 1, fixed
     geometry) over the frozen head layer of an avatar folder, in the hair mask of the hairy
     frames; colour consistency over the k-NN strand graph after a warm-up (docs/hair.md).

     physhead-mi fit scenes/fit/hair.xml -D capture=CAP -D avatar=AVATAR (double-dash)out AVATAR
     Quick: -D iterations=60 -D res=64. Ablation: -D consistency=0. Thin axes: -D thickness=2e-4.
     Long axis as the paper: -D long_axis=1.0. A strand file: -D strands=FILE -D placement=auto
     (or -D to_world="s tx ty tz"). Perturbed strands: -D noise_mm=1 -D keep_fraction=0.5. -->
<scene version="3.0.0">
    <default name="iterations" value="600"/>
    <default name="res" value="256"/>
    <default name="spp" value="1"/>
    <default name="seed" value="0"/>
    <default name="capture" value=""/>
    <default name="avatar" value=""/>
    <default name="views" value="1"/>
    <default name="threads" value="0"/>
    <default name="strands" value=""/>
    <default name="up" value="y"/>
    <default name="units" value="m"/>
    <default name="to_world" value=""/>
    <default name="placement" value="none"/>
    <default name="noise_mm" value="0"/>
    <default name="keep_fraction" value="1"/>
    <default name="thickness" value="2e-4"/>
    <default name="long_axis" value="0.5"/>
    <default name="frame" value="rmf"/>
    <default name="sh_degree" value="3"/>
    <default name="sh_degree_every" value="100"/>
    <default name="lr" value="0.05"/>
    <default name="init_rgb" value="0.2"/>
    <default name="consistency" value="1.0"/>
    <default name="consistency_k" value="8"/>
    <default name="consistency_start" value="200"/>
    <default name="consistency_colour" value="sh"/>

    <fit type="hair">
        <string name="capture" value="$capture"/>
        <string name="split" value="train"/>
        <integer name="iterations" value="$iterations"/>
        <integer name="res" value="$res"/>
        <integer name="spp" value="$spp"/>
        <integer name="seed" value="$seed"/>
        <integer name="views_per_step" value="$views"/>
        <integer name="log_every" value="1"/>
        <integer name="checkpoint_every" value="200"/>
        <integer name="checkpoint_keep" value="1"/>
        <integer name="val_every" value="0"/>
        <string name="val_splits" value="val, test"/>
        <integer name="val_spp" value="4"/>
        <integer name="threads" value="$threads"/>

        <loss>
            <float name="l1" value="0.8"/>
            <float name="dssim" value="0.2"/>
            <string name="mask" value="hair_mask_path"/>
            <string name="space" value="linear"/>
        </loss>

        <group name="features">
            <float name="lr" value="$lr"/>
            <float name="lr_final" value="0.005"/>
        </group>
        <group name="features_rest">
            <float name="lr" value="0.0025"/>
            <float name="lr_final" value="0.00025"/>
        </group>

        <model>
            <string name="avatar" value="$avatar"/>
            <string name="strands" value="$strands"/>
            <string name="up" value="$up"/>
            <string name="units" value="$units"/>
            <string name="to_world" value="$to_world"/>
            <string name="placement" value="$placement"/>
            <float name="noise_mm" value="$noise_mm"/>
            <float name="keep_fraction" value="$keep_fraction"/>
            <float name="thickness" value="$thickness"/>
            <float name="long_axis_factor" value="$long_axis"/>
            <string name="frame" value="$frame"/>
            <integer name="sh_degree" value="$sh_degree"/>
            <integer name="sh_degree_every" value="$sh_degree_every"/>
            <float name="init_rgb" value="$init_rgb"/>
            <boolean name="footprint_filter" value="true"/>
            <float name="footprint_scale" value="0.29"/>
            <float name="consistency" value="$consistency"/>
            <integer name="consistency_k" value="$consistency_k"/>
            <integer name="consistency_start" value="$consistency_start"/>
            <string name="consistency_colour" value="$consistency_colour"/>
            <integer name="metrics_spp" value="4"/>
        </model>
    </fit>
</scene>
