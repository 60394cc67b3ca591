<?xml version="1.0" encoding="utf-8"?>
<!-- The head layer at GaussianAvatars' scale (600k steps, their rates and densification
     schedule, native resolution), for cuda_ad_rgb. The 2-core schedule is scenes/fit/head.xml;
     docs/head.md says what differs and why.

     physhead-mi fit scenes/fit/head_gpu.xml -D capture=CAP -D bald=BALD (double-dash)out AVATAR -->
<scene version="3.0.0">
    <default name="iterations" value="600000"/>
    <default name="res" value="0"/>
    <default name="spp" value="1"/>
    <default name="seed" value="0"/>
    <default name="capture" value=""/>
    <default name="bald" value=""/>
    <default name="background" value="random"/>
    <default name="criterion" value="image"/>
    <default name="grad_threshold" value="2e-4"/>
    <default name="tracking_noise" value="0"/>
    <default name="refine_flame" value="false"/>

    <fit type="head">
        <string name="capture" value="$capture"/>
        <string name="split" value="train"/>
        <integer name="iterations" value="$iterations"/>
        <integer name="res" value="$res"/>
        <integer name="spp" value="$spp"/>
        <integer name="seed" value="$seed"/>
        <integer name="views_per_step" value="1"/>
        <integer name="log_every" value="100"/>
        <integer name="checkpoint_every" value="10000"/>
        <integer name="checkpoint_keep" value="3"/>
        <integer name="val_every" value="10000"/>
        <string name="val_splits" value="val, test"/>
        <integer name="val_spp" value="4"/>

        <loss>
            <float name="l1" value="0.8"/>
            <float name="dssim" value="0.2"/>
        </loss>

        <!-- GaussianAvatars' arguments/__init__.py -->
        <group name="position"><float name="lr" value="5e-3"/><float name="lr_final" value="5e-5"/>
            <float name="warmup_start" value="0.01"/></group>
        <group name="features"><float name="lr" value="2.5e-3"/></group>
        <group name="features_rest"><float name="lr" value="1.25e-4"/></group>
        <group name="opacity"><float name="lr" value="0.05"/></group>
        <group name="scaling"><float name="lr" value="0.017"/></group>
        <group name="rotation"><float name="lr" value="1e-3"/></group>
        <group name="expr"><float name="lr" value="1e-3"/></group>
        <group name="pose"><float name="lr" value="1e-5"/></group>
        <group name="translation"><float name="lr" value="1e-6"/></group>

        <model>
            <string name="bald" value="$bald"/>
            <integer name="sh_degree" value="3"/>
            <integer name="sh_every" value="1000"/>
            <float name="init_log_scale" value="0"/>
            <string name="background" value="$background"/>
            <integer name="densify_from" value="10000"/>
            <integer name="densify_until" value="600000"/>
            <integer name="densify_every" value="2000"/>
            <string name="criterion" value="$criterion"/>
            <float name="grad_threshold" value="$grad_threshold"/>
            <integer name="max_gaussians" value="200000"/>
            <float name="tracking_noise" value="$tracking_noise"/>
            <boolean name="refine_flame" value="$refine_flame"/>
        </model>
    </fit>
</scene>
