<?xml version="1.0" encoding="utf-8"?>
<!-- Fit the SH DC colours of fixed Gaussians to a capture (the smallest real fitting stage).

     physhead-mi fit scenes/fit/colors.xml -D capture=CAP -D gaussians=START.ply (double-dash)out OUT
     Quick: -D iterations=50 -D res=32. CAP can be made by
     physhead_mi.optim.colors.write_gaussian_capture (known colours); see docs/fitting.md. -->
<scene version="3.0.0">
    <default name="iterations" value="150"/>
    <default name="res" value="0"/>
    <default name="spp" value="2"/>
    <default name="seed" value="0"/>
    <default name="capture" value=""/>
    <default name="gaussians" value=""/>
    <default name="views" value="2"/>
    <default name="threads" value="0"/>

    <fit type="colors">
        <string name="capture" value="$capture"/>
        <string name="split" value="train"/>
        <integer name="iterations" value="$iterations"/>
        <integer name="res" value="$res"/>
        <integer name="spp" value="$spp"/>
        <integer name="seed" value="$seed"/>
        <integer name="views_per_step" value="$views"/>
        <integer name="log_every" value="1"/>
        <integer name="checkpoint_every" value="50"/>
        <integer name="checkpoint_keep" value="2"/>
        <integer name="val_every" value="50"/>
        <string name="val_splits" value="val, test"/>
        <integer name="val_spp" value="8"/>
        <integer name="threads" value="$threads"/>

        <loss>
            <float name="l1" value="0.8"/>
            <float name="dssim" value="0.2"/>
            <string name="mask" value="fg_mask_path"/>
            <string name="space" value="linear"/>
        </loss>

        <group name="features">
            <float name="lr" value="0.1"/>
            <float name="lr_final" value="0.01"/>
        </group>

        <model>
            <string name="gaussians" value="$gaussians"/>
            <float name="init_rgb" value="0.5"/>
        </model>
    </fit>
</scene>
