<?xml version="1.0" encoding="utf-8"?>
<!-- The evaluation (issue 19): the paper's table on the synthetic benchmark, ablation rows and
     the animation error, written as metrics.json, report.md, plots, grids and a video.

     physhead-mi evaluate scenes/eval/default.xml -D capture=CAP -D avatar=AV -D bald=BALD (double-dash)out EVAL

     Each row is the full recipe with one key changed (one -D from the default); a row without an
     avatar is fitted here (bald -> head -> hair at the iterations below). -D rows=full,single_layer
     picks rows. Quick: -D head_iterations=60 -D hair_iterations=40 -D res=64 -D max_views=2. -->
<scene version="3.0.0">
    <default name="capture" value=""/>
    <default name="avatar" value=""/>
    <default name="bald" value=""/>
    <default name="rows" value=""/>
    <default name="res" value="0"/>
    <default name="head_iterations" value="300"/>
    <default name="hair_iterations" value="200"/>
    <default name="bald_iterations" value="60"/>
    <default name="spp" value="4"/>
    <default name="max_views" value="0"/>
    <default name="motions" value=""/>
    <default name="guides" value="100, 300, 1000, all"/>
    <default name="sim" value="4x2, 16x8"/>
    <default name="seed" value="0"/>

    <evaluate>
        <string name="capture" value="$capture"/>
        <string name="bald" value="$bald"/>
        <string name="rows" value="$rows"/>
        <integer name="res" value="$res"/>
        <integer name="head_iterations" value="$head_iterations"/>
        <integer name="hair_iterations" value="$hair_iterations"/>
        <integer name="bald_iterations" value="$bald_iterations"/>
        <integer name="spp" value="$spp"/>
        <integer name="render_guides" value="300"/>
        <integer name="max_views" value="$max_views"/>
        <string name="motions" value="$motions"/>
        <string name="guides" value="$guides"/>
        <string name="sim" value="$sim"/>
        <integer name="seed" value="$seed"/>

        <!-- bald images from the texture remover, head layer, hair layer with consistency -->
        <row name="full"><string name="label" value="full"/><string name="avatar" value="$avatar"/></row>
        <!-- -D consistency=0 (the head layer is the full row's) -->
        <row name="no_consistency"><string name="label" value="w/o consistency"/>
            <float name="consistency" value="0"/><string name="head_from" value="full"/></row>
        <!-- -D bald=oracle: the ground-truth bald frames (the bald stage's upper bound) -->
        <row name="oracle_bald"><string name="label" value="oracle bald"/>
            <string name="bald" value="oracle"/></row>
        <!-- -D bald=hairy: head fitted on the hairy frames, hair on top (GaussianHaircut-like) -->
        <row name="no_layering"><string name="label" value="no layering"/>
            <string name="bald" value="hairy"/></row>
        <!-- -D hair=false (with bald=hairy): every Gaussian bound to FLAME (GaussianAvatars-like) -->
        <row name="single_layer"><string name="label" value="single layer"/>
            <string name="bald" value="hairy"/><boolean name="hair" value="false"/></row>
    </evaluate>
</scene>
