<?xml version="1.0" encoding="utf-8"?>
<!-- Two facing unit squares at unit distance (parallel, aligned): the form
     factor between them is 0.199825 (Howell's catalogue, C-11). The bottom
     plate ("receiver", z = 0, facing +z) reflects rho; the top plate
     ("source", z = 1, facing -z) emits radiance 1 and is black, so the exact
     solution is L_receiver = rho * 0.199825, L_source = 1. -->
<scene version="3.0.0">
    <default name="rho" value="0.5"/>

    <integrator type="stochastic_iteration"/>

    <bsdf type="diffuse" id="grey">
        <rgb name="reflectance" value="$rho"/>
    </bsdf>
    <bsdf type="diffuse" id="black">
        <rgb name="reflectance" value="0"/>
    </bsdf>

    <shape type="rectangle" id="receiver">
        <transform name="to_world">
            <scale value="0.5"/>
        </transform>
        <ref id="grey"/>
    </shape>

    <shape type="rectangle" id="source">
        <transform name="to_world">
            <scale value="0.5"/>
            <rotate x="1" angle="180"/>
            <translate z="1"/>
        </transform>
        <ref id="black"/>
        <emitter type="area">
            <rgb name="radiance" value="1"/>
        </emitter>
    </shape>

    <sensor type="perspective">
        <float name="fov" value="100"/>
        <transform name="to_world">
            <lookat origin="0.45, 0, 0.5" target="-1, 0, 0.5" up="0, 0, 1"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="4"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="64"/>
            <integer name="height" value="64"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
