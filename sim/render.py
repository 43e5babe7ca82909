"""Rasterized camera images and depth of the town (moderngl, headless EGL).

One standalone OpenGL 3.3 context (Mesa llvmpipe on CPUs, the vendor driver on GPUs) holds the
town's static triangles (one vertex buffer sorted by tile, draw group and shading class), the
texture array, and the dynamic object templates. A frame is:

1. the static sun shadow map, re-rendered only when the car has moved ``shadow_recentre_m``
   from its centre or the sun changed (dynamic objects get contact shadows instead);
2. per camera: the instanced dynamic objects first (near occluders; low-polygon versions beyond
   ``instance_lod_m``), then the tiles within ``cull_radius_m`` that meet the view frustum,
   front to back, one multi-draw-indirect call per group and shading class: main geometry,
   near-field details (markings, poles, signs, curbs, trunks) within ``detail_radius_m``, bare
   branches when crowns are sparse, crowns (low-polygon beyond ``foliage_lod_m``; alpha-cut
   when sparse); then the sky behind everything;
3. post-processing in numpy/cv2: exposure (fixed or automatic), ACES tone curve, lens fog
   (blur + veil + glow), vignetting, seeded sensor noise, 8-bit quantization.

Every shading class (ground, buildings, other static, dynamic objects) and condition (night,
snow, wet, sparse foliage) gets its own compiled program: llvmpipe runs a lean shader much
faster than one general shader with every branch.

Projection convention (exact pinhole, pixel centres on integers): a point (x, y, z) in the
camera's optical frame (x right, y down, z forward) lands at continuous pixel coordinates
``u = fx * x / z + s * y / z + cx``, ``v = fy * y / z + cy``, and pixel (row r, column c) is
the sample at (u, v) = (c, r); i.e. the OpenGL window coordinate is (u + 0.5, v + 0.5). The
returned depth is the optical-frame z (metres) of the surface seen through that pixel centre,
+inf where only sky is seen. Depth is rendered as a float32 colour target from the
perspective-correct interpolated view z, so it is exact up to float rounding.

Lenses: a camera whose CameraInfo has distortion (``plumb_bob``, ``rational_polynomial``,
``equidistant``; see sim/lens.py) is rasterized as its covering pinhole (same optical frame, every
ray of the lens inside it) and the HDR image is resampled through the lens (``cv2.remap``, tables
computed once per camera) before post-processing, so exposure, vignetting (by each pixel's field
angle) and noise act on the sensor's pixels. Its depth is the pinhole depth at the nearest pinhole
pixel to each output pixel's ray. A camera without distortion takes none of this.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import moderngl
import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from da4ad.io.config import StrictModel
from da4ad.io.errors import InputError
from da4ad.io.records import CameraInfo

from .conditions import Condition, kelvin_to_rgb
from .lens import LensMap, has_lens, lens_map
from .textures import LAYER
from .town.build import Town
from .town.mesh import (CLASS_BUILDING, CLASS_GROUND, CLASS_OBJECT, CLASS_OTHER, GROUP_BRANCH, GROUP_DETAIL,
                        GROUP_FOLIAGE, GROUP_FOLIAGE_FAR, GROUP_MAIN, MATERIAL_PROPS, VERTEX_FORMAT, Material)
from .town.objects import LOD_SUFFIX, PERSON_PIVOTS
from .town.records import Instance


class RenderConfig(StrictModel):
    """Renderer settings (metres unless noted)."""

    cull_radius_m: float = Field(150.0, gt=10.0)  # static tiles farther than this are not drawn
    near_m: float = Field(0.1, gt=0.0)  # near clip plane
    far_m: float = Field(600.0, gt=10.0)  # far clip plane
    shadow_map_size: int = Field(2048, ge=256, le=8192)  # texels per edge, static shadow map
    shadow_extent_m: float = Field(240.0, gt=20.0)  # ground square covered by the static map
    shadow_recentre_m: float = Field(45.0, gt=1.0)  # re-render when the car is this far off centre
    max_lights: int = Field(8, ge=0, le=16)  # nearest street lights lit at night
    light_radius_m: float = Field(70.0, gt=1.0)  # street lights farther away are ignored
    haze_density: float = Field(0.0012, ge=0.0)  # 1/m aerial perspective in clear air
    instance_radius_m: float = Field(120.0, gt=1.0)  # dynamic objects farther away are skipped
    instance_lod_m: float = Field(35.0, ge=0.0)  # farther objects use low-polygon templates
    detail_radius_m: float = Field(75.0, gt=1.0)  # small static details (markings, poles, signs)
    branch_radius_m: float = Field(110.0, gt=1.0)  # bare branches (when crowns are sparse)
    foliage_lod_m: float = Field(25.0, ge=0.0)  # beyond this, tiles use low-polygon crowns
    # unitless: pixel density of a distorted camera's covering pinhole render relative to its fx, fy
    lens_render_scale: float = Field(1.0, gt=0.0, le=4.0)


MAX_MATERIALS = 24
_MAT_DEFINES = "\n".join(f"#define MAT_{m.name} {int(m)}" for m in Material)

_INSTANCE_GLSL = """
// Instanced objects: animate a pedestrian's limbs (bones 1-4 swing about hips/shoulders around
// the object y axis), then apply the instance's model matrix (rows i_r0..i_r2).
void instance_transform(inout vec3 p, inout vec3 n, int mat, float bone_f, vec4 r0, vec4 r1,
                        vec4 r2, float phase) {
    if (mat == MAT_PERSON) {
        int bone = int(bone_f + 0.5);
        if (bone > 0) {
            float sgn = (bone == 1 || bone == 4) ? 1.0 : -1.0;
            float a = sgn * (bone < 3 ? 0.42 : 0.35) * sin(phase);
            vec3 pv = u_pivots[bone];
            vec3 q = p - pv;
            float c = cos(a), s = sin(a);
            p = pv + vec3(c * q.x + s * q.z, q.y, -s * q.x + c * q.z);
            n = vec3(c * n.x + s * n.z, n.y, -s * n.x + c * n.z);
        }
    }
    vec4 p4 = vec4(p, 1.0);
    p = vec3(dot(r0, p4), dot(r1, p4), dot(r2, p4));
    n = normalize(vec3(dot(r0.xyz, n), dot(r1.xyz, n), dot(r2.xyz, n)));
}
"""

# Sky radiance along a world direction (gradient, sun glow and disc, a cloud layer); used by
# the sky pass and by reflections.
_SKY_GLSL = """
vec3 sky_color(vec3 d) {
    float h = clamp(d.z, 0.0, 1.0);
    vec3 c = mix(u_sky_hor, u_sky_zen, sqrt(h));
    float sd = max(dot(d, u_sun_dir), 0.0);
    c += u_sun_col * (0.15 * pow(sd, 6.0) + 6.0 * pow(sd, 400.0)) * (1.0 - u_cloud);
    if (d.z > 0.02 && u_cloud > 0.0) {
        vec2 cp = d.xy / d.z * 0.0035;
        float cn = 0.65 * texture(u_tex, vec3(cp, NOISE_LAYER)).r
                 + 0.35 * texture(u_tex, vec3(cp * 5.0, NOISE_LAYER)).g;
        float cm = smoothstep(1.0 - u_cloud, 1.15 - 0.6 * u_cloud, cn);
        c = mix(c, u_cloud_col * (0.85 + 0.3 * cn), cm * smoothstep(0.02, 0.2, d.z));
    }
    if (d.z < 0.0) c = u_sky_hor * 0.8;
    return c;
}
"""

_VS = """
in vec3 in_pos; in vec3 in_nrm; in vec2 in_uv; in float in_layer; in float in_mat;
in vec3 in_tint; in float in_aux;
in vec4 i_r0; in vec4 i_r1; in vec4 i_r2; in vec4 i_ca; in vec4 i_cb;
uniform mat4 u_vp;
uniform vec3 u_pivots[5];
uniform vec3 u_cam; uniform float u_fog;
out vec3 v_world; out vec3 v_nrm; out vec2 v_uv; out float v_aux; out float v_fog;
flat out vec3 v_tint; flat out float v_layer; flat out float v_mat; flat out vec4 v_cb;
#ifdef MASK
in float in_flag; uniform float u_flag; flat out float v_flag;
#endif
INSTANCE_GLSL
void main() {
    vec3 p = in_pos; vec3 n = in_nrm; vec3 tint = in_tint;
    int mat = int(in_mat + 0.5);
#ifdef INSTANCED
    instance_transform(p, n, mat, in_aux, i_r0, i_r1, i_r2, i_ca.w);
    if (mat == MAT_PERSON)
        tint = in_tint.r > 1.5 ? i_cb.rgb : (in_tint.r > 0.5 ? i_ca.rgb : vec3(1.0));
    else
        tint = i_ca.rgb * in_tint;  // cars' templates are untinted (1): their paint is the instance colour
    v_cb = i_cb;
#else
    v_cb = vec4(0.0);
#endif
#ifdef MASK
#ifdef INSTANCED
    v_flag = u_flag;
#else
    v_flag = in_flag;
#endif
#endif
    v_world = p; v_nrm = n; v_uv = in_uv; v_tint = tint; v_aux = in_aux;
    v_layer = in_layer; v_mat = in_mat;
    v_fog = exp(-u_fog * distance(p, u_cam));  // fog transmittance, per vertex (smooth enough)
    gl_Position = u_vp * vec4(p, 1.0);
}
"""

_FS = """
// One program per (material class, condition flags): llvmpipe runs a lean shader much faster
// than one with every branch, so CLASS selects what is compiled in.
uniform sampler2DArray u_tex;
uniform sampler2DShadow u_shadow;
uniform mat4 u_light_vp; uniform float u_bias;
uniform vec3 u_cam;
uniform vec3 u_sun_dir; uniform vec3 u_sun_col; uniform float u_shadow_strength;
uniform vec3 u_amb;
uniform vec3 u_sky_zen; uniform vec3 u_sky_hor;
uniform vec3 u_fog_col;
uniform float u_snow; uniform float u_wet;
uniform vec3 u_foliage[4]; uniform int u_n_foliage; uniform float u_density;
uniform float u_window_frac;
uniform int u_n_lights; uniform vec3 u_light_pos[16]; uniform vec3 u_light_col;
uniform vec3 u_head_pos[2]; uniform vec3 u_head_dir; uniform vec3 u_head_col;
uniform vec4 u_view_z;  // row 3 of world->optical: optical z = dot(u_view_z, (p, 1))
in vec3 v_world; in vec3 v_nrm; in vec2 v_uv; in float v_aux; in float v_fog;
flat in vec3 v_tint; flat in float v_layer; flat in float v_mat; flat in vec4 v_cb;
layout(location = 0) out vec4 o_col;
layout(location = 1) out float o_depth;
#ifdef MASK
flat in float v_flag;
layout(location = 2) out float o_flag;
#endif
const float SNOW_AFF[MAXMAT] = float[MAXMAT](SNOW_AFF_VALUES);

float hash12(vec2 p) {
    vec3 p3 = fract(vec3(p.xyx) * 0.1031);
    p3 += dot(p3, p3.yzx + 33.33);
    return fract((p3.x + p3.y) * p3.z);
}

vec3 sky_simple(vec3 d) {  // reflections: the sky gradient without clouds
    return mix(u_sky_hor, u_sky_zen, sqrt(clamp(d.z, 0.0, 1.0)));
}

void main() {
    int mat = int(v_mat + 0.5);
    vec4 tx = texture(u_tex, vec3(v_uv, v_layer));
#ifdef FOLIAGE
    float keep = 1.0 - u_density + (fract(v_aux * 7.31) - 0.5) * 0.2;
    if (tx.a < keep) discard;
#endif
    vec3 n = normalize(v_nrm);
#if CLASS == CLASS_OTHER
    if (!gl_FrontFacing) n = -n;  // two-sided foliage and signs
#endif
    vec3 tint = v_tint;
    float spec = 0.0;  // mirror-like reflectance
    float rough = 0.0;  // sun highlight strength
#if CLASS == CLASS_OTHER
    bool leafy = (mat == MAT_FOLIAGE || mat == MAT_FOLIAGE_FAR);
    if (leafy && u_n_foliage > 0) {
        int k = int(fract(v_aux) * float(u_n_foliage));
        tint = u_foliage[min(k, u_n_foliage - 1)] * v_tint * 1.35;  // palette ~ final albedo
    }
    vec3 alb = tx.rgb * tint;
#elif CLASS == CLASS_GROUND
    vec3 alb = tx.rgb * tint;
#else
    // Facades and cars: alpha 1 marks tintable paint/wall, ~0.5 trim, 0 glass.
    vec3 alb = tx.rgb * mix(vec3(1.0), tint, step(0.9, tx.a));
    bool glass = tx.a < 0.1 && (mat == MAT_FACADE || mat == MAT_CAR);
    if (glass) { spec = 0.35; rough = 1.0; }
#if CLASS == CLASS_OBJECT
    if (mat == MAT_CAR && tx.a > 0.9) { spec = 0.06; rough = 0.5; }
#endif
#endif
    alb *= alb;  // sRGB-ish texture -> linear albedo
#if CLASS == CLASS_GROUND
    bool road = mat <= MAT_PAINT;
    bool lane_ok = road && v_aux < 50.0;
    float track = 0.0;
    if (road) {  // large-scale tone variation hides the 4 m repetition of the asphalt
        alb *= 0.8 + 0.4 * texture(u_tex, vec3(v_world.xy / 48.0, NOISE_LAYER)).r;
        if (lane_ok) {  // wheel tracks: worn darker, cleared of snow, wetter
            float q = mod(abs(v_aux), LANE_W) - LANE_W * 0.5;
            track = smoothstep(0.35, 0.1, abs(abs(q) - 0.8));
            if (mat == MAT_ROAD) alb *= 1.0 - 0.12 * track;
        }
    }
#endif
#if defined(SNOW) || (defined(WET) && CLASS == CLASS_GROUND)
    vec4 nz = texture(u_tex, vec3(v_world.xy / 64.0, NOISE_LAYER));
    float wear = texture(u_tex, vec3(v_world.xy / 9.0, NOISE_LAYER)).g;
#endif
#if defined(WET) && CLASS == CLASS_GROUND
    float wa = u_wet * (mat <= MAT_PAINT ? 1.0 : (mat == MAT_GRASS ? 0.2 : 0.65))
               * smoothstep(0.3, 0.8, n.z);
    float puddle = road ? max(smoothstep(0.25, 0.75, nz.a + 0.25 * wear - 0.2), 1.0 - tx.a) * u_wet
                        : 0.0;  // puddles, and water in cracks
    alb *= mix(1.0, 0.42, wa) * (1.0 - 0.55 * puddle);
    spec = wa * (0.18 + 0.8 * puddle);
    rough = wa * 2.0;
#endif
#ifdef SNOW
    float cover = u_snow * SNOW_AFF[mat] * smoothstep(0.35, 0.85, n.z);
    float patchy = smoothstep(0.15, 0.75, nz.g * 0.7 + wear * 0.5 + u_snow * 0.35);
#if CLASS == CLASS_GROUND
    if (road) cover *= patchy * (1.0 - 0.85 * track) * (lane_ok ? 1.0 : 0.6);
    else cover *= mix(0.55, 1.0, patchy);
#else
    cover *= mix(0.55, 1.0, patchy);
#endif
    cover = clamp(cover * 1.4, 0.0, 1.0);
    vec3 snow_tx = texture(u_tex, vec3(v_world.xy / 2.0, SNOW_LAYER)).rgb;
    alb = mix(alb, snow_tx * snow_tx * 0.95, cover);
    spec *= 1.0 - cover;
#endif
    // Lighting (linear HDR): sun with a shadow-map lookup, hemispheric sky light.
    float ndl = max(dot(n, u_sun_dir), 0.0);
#if CLASS == CLASS_OTHER
    if (leafy) ndl = 0.35 + 0.65 * ndl;  // thin leaves transmit light
#endif
    float vis = 1.0;
    if (ndl > 0.0) {
        vec4 ls = u_light_vp * vec4(v_world + n * 0.06, 1.0);
        vec3 sp = ls.xyz * 0.5 + 0.5;
        if (sp.x > 0.0 && sp.x < 1.0 && sp.y > 0.0 && sp.y < 1.0)
            vis = texture(u_shadow, vec3(sp.xy, sp.z - u_bias));
    }
    vis = mix(1.0, vis, u_shadow_strength);
    float hemi = 0.55 + 0.45 * n.z;
#if CLASS == CLASS_BUILDING
    hemi *= 0.75 + 0.25 * smoothstep(0.0, 6.0, v_world.z - GROUND_Z);  // darker near the street
#endif
    vec3 light = u_sun_col * (ndl * vis) + u_amb * hemi;
    vec3 emit = vec3(0.0);
#if defined(WET) || CLASS == CLASS_BUILDING || CLASS == CLASS_OBJECT
    vec3 V = normalize(u_cam - v_world);
#endif
#ifdef NIGHT
    for (int i = 0; i < u_n_lights; ++i) {
        vec3 L = u_light_pos[i] - v_world;
        float d2 = dot(L, L);
        vec3 Ld = L * inversesqrt(d2);
        float w = smoothstep(-0.1, 0.6, Ld.z) / (1.0 + d2);  // lamps shine downwards
        light += u_light_col * (max(dot(n, Ld), 0.0) * w);
#if defined(WET) || CLASS == CLASS_BUILDING || CLASS == CLASS_OBJECT
        if (spec > 0.0)
            light += u_light_col * (spec * 25.0 * pow(max(dot(n, normalize(Ld + V)), 0.0), 60.0) * w);
#endif
    }
    for (int i = 0; i < 2; ++i) {
        vec3 L = u_head_pos[i] - v_world;
        float d2 = dot(L, L);
        vec3 Ld = L * inversesqrt(d2);
        float cone = smoothstep(0.88, 0.97, dot(-Ld, u_head_dir));
        light += u_head_col * (max(dot(n, Ld), 0.0) * cone / (1.0 + d2));
    }
#if CLASS == CLASS_BUILDING
    if (glass) {  // a share of the windows is lit
        vec2 cell = floor(v_uv);
        if (hash12(cell + vec2(v_aux * 131.0, v_aux * 71.0)) < u_window_frac)
            emit += vec3(1.0, 0.72, 0.42) * (0.5 + 0.5 * hash12(cell * 3.1 + v_aux));
    }
    if (mat == MAT_SHOP_SIGN) emit += alb * 1.2;
#elif CLASS == CLASS_OTHER
    if (mat == MAT_LAMP && n.z < -0.5) emit += u_light_col * 6.0;
#elif CLASS == CLASS_OBJECT
    if (mat == MAT_CAR && v_cb.w > 0.5) {
        if (abs(tx.a - 0.5) < 0.06) emit += vec3(4.0, 3.8, 3.4);
        if (abs(tx.a - 0.25) < 0.06) emit += vec3(2.0, 0.1, 0.05);
    }
#endif
#endif
#if CLASS == CLASS_OTHER
    if (mat == MAT_SIGNAL) {
        float state = floor(hash12(floor(v_world.xy / 20.0)) * 2.0);  // red or green per junction
        emit += v_tint * 3.0 * ((int(v_aux + 0.5) == int(state) * 2) ? 1.0 : 0.03);
    }
#endif
    vec3 col = alb * light + emit;
#if defined(WET) || CLASS == CLASS_BUILDING || CLASS == CLASS_OBJECT
    if (spec > 0.0) {  // sky reflection with Schlick Fresnel, and the sun highlight
        float c = 1.0 - max(dot(n, V), 0.0);
        float c2 = c * c;
        col += sky_simple(reflect(-V, n)) * (spec * (0.04 + 0.96 * c2 * c2 * c) * 1.5);
        col += u_sun_col * (vis * rough * 0.6 * pow(max(dot(n, normalize(u_sun_dir + V)), 0.0), 120.0));
    }
#endif
    col = mix(u_fog_col, col, v_fog);  // fog and aerial haze
    o_col = vec4(col, 1.0);
    o_depth = dot(u_view_z, vec4(v_world, 1.0));  // exact: affine in the interpolated position
#ifdef MASK
    o_flag = v_flag;  // change-mask bits of the surface (sim/town/changes.py)
#endif
}
"""

_SKY_VS = """
in vec2 in_xy;
out vec2 v_xy;
void main() { v_xy = in_xy; gl_Position = vec4(in_xy, 1.0, 1.0); }
"""

_SKY_FS = """
uniform sampler2DArray u_tex;
uniform mat3 u_ray;   // NDC (x, y, 1) -> world direction (unnormalized)
uniform vec3 u_sun_dir; uniform vec3 u_sun_col;
uniform vec3 u_sky_zen; uniform vec3 u_sky_hor; uniform float u_cloud; uniform vec3 u_cloud_col;
uniform float u_fog; uniform vec3 u_fog_col;
in vec2 v_xy;
layout(location = 0) out vec4 o_col;
layout(location = 1) out float o_depth;
SKY_GLSL
void main() {
    vec3 d = normalize(u_ray * vec3(v_xy, 1.0));
    vec3 c = sky_color(d);
    // Fog hides the sky near the horizon (and all of it in dense fog).
    float f = exp(-u_fog * 600.0 / max(d.z + 0.05, 0.05));
    o_col = vec4(mix(u_fog_col, c, f), 1.0);
    o_depth = uintBitsToFloat(0x7F800000u);  // +inf: no surface
}
"""

_DEPTH_VS = """
in vec3 in_pos; in vec2 in_uv; in float in_layer; in float in_mat; in float in_aux;
in vec3 in_nrm;
in vec4 i_r0; in vec4 i_r1; in vec4 i_r2; in vec4 i_ca;
uniform mat4 u_vp; uniform vec4 u_view_z; uniform vec3 u_pivots[5];
uniform vec3 u_origin; uniform float u_refl[MAXMAT];
out vec2 v_uv; out float v_viewz; out float v_refl;
flat out float v_layer; flat out float v_mat; out float v_aux;
INSTANCE_GLSL
void main() {
    vec3 p = in_pos; vec3 n = in_nrm;
    int mat = int(in_mat + 0.5);
#ifdef INSTANCED
    instance_transform(p, n, mat, in_aux, i_r0, i_r1, i_r2, i_ca.w);
#endif
    v_uv = in_uv; v_layer = in_layer; v_mat = in_mat; v_aux = in_aux;
    v_viewz = dot(u_view_z, vec4(p, 1.0));
    // LiDAR intensity: material reflectivity times an incidence factor (per vertex: it varies
    // slowly, and the fragment shader stays minimal).
    v_refl = u_refl[mat] * (0.3 + 0.7 * abs(dot(n, normalize(p - u_origin))));
    gl_Position = u_vp * vec4(p, 1.0);
}
"""

# Shadow and LiDAR depth passes: z only (shadow) or (view z, intensity) (LiDAR).
_DEPTH_FS = """
uniform sampler2DArray u_tex; uniform float u_density;
in vec2 v_uv; in float v_viewz; in float v_refl;
flat in float v_layer; flat in float v_mat; in float v_aux;
#ifdef LIDAR
layout(location = 0) out vec2 o_out;
#endif
void main() {
    int mat = int(v_mat + 0.5);
#ifdef FOLIAGE
    float a = texture(u_tex, vec3(v_uv, v_layer)).a;
    float keep = 1.0 - u_density + (fract(v_aux * 7.31) - 0.5) * 0.2;
    if (a < keep) discard;
#endif
#ifdef LIDAR
    o_out = vec2(v_viewz, v_refl);
#endif
}
"""


def _uniform(prog: moderngl.Program, name: str) -> moderngl.Uniform:
    """The uniform ``name`` of ``prog`` (a program's other members are blocks, attributes, varyings)."""
    member = prog[name]
    if not isinstance(member, moderngl.Uniform):
        raise TypeError(f"shader member {name!r} is a {type(member).__name__}, not a uniform")
    return member


def _program_source(body: str, defines: Mapping[str, str | int | float]) -> str:
    head = ["#version 330", _MAT_DEFINES, f"#define MAXMAT {MAX_MATERIALS}",
            f"#define NOISE_LAYER {float(LAYER['noise'])}", f"#define SNOW_LAYER {float(LAYER['snow'])}"]
    head += ["#define CLASS_GROUND 0", "#define CLASS_BUILDING 1", "#define CLASS_OTHER 2",
             "#define CLASS_OBJECT 3"]
    if "CLASS" not in defines:
        head.append("#define CLASS 2")
    aff = [0.0] * MAX_MATERIALS
    for m, props in MATERIAL_PROPS.items():
        aff[int(m)] = props[0]
    head.append("#define SNOW_AFF_VALUES " + ", ".join(f"{a:.3f}" for a in aff))
    head += [f"#define {k} {v}" for k, v in defines.items()]
    body = body.replace("INSTANCE_GLSL", _INSTANCE_GLSL).replace("SKY_GLSL", _SKY_GLSL)
    return "\n".join(head) + "\n" + body


def projection_matrix(cam: CameraInfo, near: float, far: float) -> np.ndarray:
    """(4,4) OpenGL clip matrix from the camera's optical frame (see the module docstring:
    image row v maps to window y = v + 0.5, so the framebuffer rows are image rows)."""
    K = np.asarray(cam.K, float)
    W, H = cam.width, cam.height
    a = (far + near) / (far - near)
    b = -2.0 * far * near / (far - near)
    return np.array([
        [2 * K[0, 0] / W, 2 * K[0, 1] / W, 2 * (K[0, 2] + 0.5) / W - 1, 0.0],
        [0.0, 2 * K[1, 1] / H, 2 * (K[1, 2] + 0.5) / H - 1, 0.0],
        [0.0, 0.0, a, b],
        [0.0, 0.0, 1.0, 0.0]])


def _look_ortho(direction: np.ndarray, centre: np.ndarray, corners: np.ndarray, margin: float
                ) -> np.ndarray:
    """(4,4) world -> clip orthographic matrix looking along ``direction`` (unit, towards the
    scene) that contains ``corners`` (N,3) with ``margin`` metres of depth slack."""
    f = direction / np.linalg.norm(direction)
    up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    V = np.eye(4)
    V[0, :3], V[1, :3], V[2, :3] = r, u, -f
    V[:3, 3] = -V[:3, :3] @ centre
    pc = (V[:3, :3] @ (corners - centre).T).T
    lo, hi = pc.min(0), pc.max(0)
    z_near, z_far = -hi[2] - margin, -lo[2] + margin  # eye looks down -z
    O = np.eye(4)
    O[0, 0], O[0, 3] = 2 / (hi[0] - lo[0]), -(hi[0] + lo[0]) / (hi[0] - lo[0])
    O[1, 1], O[1, 3] = 2 / (hi[1] - lo[1]), -(hi[1] + lo[1]) / (hi[1] - lo[1])
    O[2, 2], O[2, 3] = -2 / (z_far - z_near), -(z_far + z_near) / (z_far - z_near)
    return O @ V


def camera_info(name: str, width: int, height: int, fx: float, fy: float | None = None,
                cx: float | None = None, cy: float | None = None,
                position_m: tuple[float, float, float] = (1.5, 0.0, 1.6), yaw_deg: float = 0.0,
                pitch_deg: float = 5.0) -> CameraInfo:
    """A CameraInfo mounted at ``position_m`` in the body frame (FLU), looking along body +x
    turned by yaw (left positive) and pitched down by ``pitch_deg``; cx, cy default to the
    image centre ((W-1)/2 would be the exact centre; we use W/2, H/2 as the config does)."""
    from scipy.spatial.transform import Rotation

    fy = fx if fy is None else fy
    cx = width / 2 if cx is None else cx
    cy = height / 2 if cy is None else cy
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    R0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical -> FLU axes
    R = Rotation.from_euler("ZY", [np.radians(yaw_deg), np.radians(pitch_deg)]).as_matrix() @ R0
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position_m
    return CameraInfo(name, int(width), int(height), K, T)


def _aces(x: np.ndarray) -> np.ndarray:
    """Narkowicz's fit of the ACES filmic tone curve (linear HDR -> [0, 1])."""
    return np.clip((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)


_HDR_MAX = 64.0
_LUT_N = 4096
# Display value for exposed HDR x, tabulated on sqrt(x) (fine steps in the shadows).
_LUT = (_aces((np.linspace(0.0, 1.0, _LUT_N) ** 2) * _HDR_MAX) ** (1 / 2.2)).astype(np.float32)


def _display(x: np.ndarray) -> np.ndarray:
    """ACES tone curve and 2.2 display gamma of exposed linear HDR values (any shape)."""
    idx = np.sqrt(np.clip(x, 0.0, _HDR_MAX) * np.float32(1.0 / _HDR_MAX)) * np.float32(_LUT_N - 1)
    return _LUT[(idx + 0.5).astype(np.int32)]


@dataclass
class _CameraTarget:
    info: CameraInfo  # what is rasterized: the camera, or its covering pinhole when it has a lens
    fbo: moderngl.Framebuffer  # HDR colour + optical z + depth buffer
    color: moderngl.Texture  # RGBA16F linear HDR
    depth: moderngl.Texture  # R32F optical z
    proj: np.ndarray
    falloff: np.ndarray  # (H, W, 1) float32 of the output image: 1 - cos^4 of the pixel's field angle
    lens: LensMap | None = None  # a distorted camera: its output pixels in the pinhole render
    mask_fbo: moderngl.Framebuffer | None = None  # change mask: colour, optical z, flag (made on first use)
    flag: moderngl.Texture | None = None  # R32F change-mask bits


class Renderer:
    """Renders camera images + depth of a :class:`~da4ad.sim.town.build.Town` (one GL context)."""

    def __init__(self, town: Town, cameras: list[CameraInfo], config: RenderConfig | None = None,
                 ctx: moderngl.Context | None = None) -> None:
        self.town = town
        self.cfg = config or RenderConfig()
        # The stubs type each keyword setting as a dict; moderngl takes backend as a string.
        self.ctx = ctx or moderngl.create_standalone_context(backend="egl")  # type: ignore[arg-type]
        with self.ctx:
            self._init_resources(town, cameras)

    def _init_resources(self, town: Town, cameras: list[CameraInfo]) -> None:
        ctx = self.ctx
        self.cameras = list(cameras)
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise InputError(f"renderer: camera names must be unique, got {names}")
        mesh = town.mesh
        self.mesh = mesh
        self.vbo = ctx.buffer(mesh.vertices.tobytes())
        self.identity_inst = ctx.buffer(np.array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 1, 1, 1, 0,
                                                  0, 0, 0, 0], np.float32).tobytes())
        tex = town.textures.images
        self.tex = ctx.texture_array((tex.shape[2], tex.shape[1], tex.shape[0]), 4, tex.tobytes())
        self.tex.build_mipmaps()
        self.tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
        self.tex.repeat_x = self.tex.repeat_y = True
        self.templates = {k: ctx.buffer(v.tobytes()) for k, v in town.templates.items()}
        self.template_vertices = {k: len(v) for k, v in town.templates.items()}
        # Bounding radius of each template (for culling instances).
        self.template_radius = {k: float(np.linalg.norm(v[:, :3], axis=1).max())
                                for k, v in town.templates.items()}
        self.inst_buf = ctx.buffer(reserve=20 * 4 * 4096, dynamic=True)
        self.indirect = ctx.buffer(reserve=20 * (len(mesh.tiles) + 1), dynamic=True)
        self.sky_vbo = ctx.buffer(np.array([-1, -1, 3, -1, -1, 3], np.float32).tobytes())
        self._programs: dict[tuple, moderngl.Program] = {}
        self._vaos: dict[tuple, moderngl.VertexArray] = {}
        self.sky_prog = ctx.program(vertex_shader=_program_source(_SKY_VS, {}),
                                    fragment_shader=_program_source(_SKY_FS, {}))
        self.sky_vao = ctx.vertex_array(self.sky_prog, [(self.sky_vbo, "2f", "in_xy")])


        self.targets = {c.name: self._target(c) for c in self.cameras}
        # Shadow maps.
        n = self.cfg.shadow_map_size
        self.shadow_tex = ctx.depth_texture((n, n))
        self.shadow_tex.compare_func = "<="
        self.shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.shadow_tex.repeat_x = self.shadow_tex.repeat_y = False
        self.shadow_fbo = ctx.framebuffer(depth_attachment=self.shadow_tex)
        self._shadow_key: tuple | None = None
        self._shadow_centre = np.zeros(3)
        self.shadow_vp = np.eye(4)
        self._shadow_bias = 0.0
        self.light_tree = cKDTree(town.street_lights) if len(town.street_lights) else None
        self.tile_centre = mesh.bounds.mean(1)
        self.tile_radius = np.linalg.norm(mesh.bounds[:, 1] - mesh.bounds[:, 0], axis=1) / 2
        b = mesh.bounds
        self.tile_corners = np.stack([np.stack([b[:, i, 0], b[:, j, 1], b[:, k, 2]], -1)
                                      for i in (0, 1) for j in (0, 1) for k in (0, 1)], 1)
        self.tile_m = float(town.config.tile_m)
        keys = mesh.tiles
        self.grid_origin = keys.min(0) if len(keys) else np.zeros(2, np.int64)
        size = (keys.max(0) - self.grid_origin + 1) if len(keys) else np.ones(2, np.int64)
        self.tile_grid = np.full(tuple(int(v) for v in size), -1, np.int64)
        if len(keys):
            self.tile_grid[keys[:, 0] - self.grid_origin[0], keys[:, 1] - self.grid_origin[1]] = \
                np.arange(len(keys))
        self.ground_z = float(np.median(mesh.bounds[:, 0, 2]))
        self.last_stats: dict[str, int] = {}
        self._noise_pool: np.ndarray | None = None
        self._members: dict[int, dict[str, moderngl.Uniform]] = {}
        self._flag_buffers: dict[str, tuple[moderngl.Buffer, moderngl.Buffer]] = {}

    # -- resources --------------------------------------------------------------------------
    def _target(self, cam: CameraInfo) -> _CameraTarget:
        ctx = self.ctx
        if int(cam.width) <= 0 or int(cam.height) <= 0 or np.asarray(cam.K).shape != (3, 3):
            raise InputError(f"camera {cam.name}: needs positive width/height and a 3x3 K")
        lens = lens_map(cam, self.cfg.lens_render_scale) if has_lens(cam) else None
        if lens is not None:
            cam = lens.pinhole
        W, H = int(cam.width), int(cam.height)
        color = ctx.texture((W, H), 4, dtype="f2")
        depth = ctx.texture((W, H), 1, dtype="f4")
        fbo = ctx.framebuffer([color, depth], ctx.depth_renderbuffer((W, H)))
        K = np.asarray(cam.K, float)
        u, v = np.meshgrid(np.arange(W), np.arange(H))
        r2 = ((u - K[0, 2]) / K[0, 0]) ** 2 + ((v - K[1, 2]) / K[1, 1]) ** 2
        fall = (1.0 - 1.0 / (1.0 + r2) ** 2).astype(np.float32)[..., None] if lens is None else lens.falloff
        return _CameraTarget(cam, fbo, color, depth,
                             projection_matrix(cam, self.cfg.near_m, self.cfg.far_m), fall, lens)

    def _program(self, kind: str, defines: tuple[tuple[str, str], ...]) -> moderngl.Program:
        key = (kind, defines)
        if key not in self._programs:
            d = dict(defines)
            d["LANE_W"] = f"{self.town.route.config.lane_width_m:.4f}"
            d["GROUND_Z"] = f"{self.ground_z:.3f}"
            if kind == "main":
                vs, fs = _VS, _FS
            else:
                vs, fs = _DEPTH_VS, _DEPTH_FS
            prog = self.ctx.program(vertex_shader=_program_source(vs, d),
                                    fragment_shader=_program_source(fs, d))
            self._programs[key] = prog
            if "u_tex" in prog:
                prog["u_tex"] = 0
            if "u_shadow" in prog:
                prog["u_shadow"] = 1
            if "u_pivots" in prog:
                piv = np.zeros((5, 3), np.float32)
                for b, p in PERSON_PIVOTS.items():
                    piv[b] = p
                _uniform(prog, "u_pivots").write(piv.tobytes())
            arr = np.zeros(MAX_MATERIALS, np.float32)
            for name, idx in (("u_snow_aff", 0), ("u_wet_aff", 1), ("u_refl", 2)):
                if name in prog:
                    for m, props in MATERIAL_PROPS.items():
                        arr[int(m)] = props[idx]
                    _uniform(prog, name).write(arr.tobytes())
        return self._programs[key]

    def _vao(self, prog_key: tuple, source: str) -> moderngl.VertexArray:
        """VAO binding a program to the static buffer or a template (+ the instance buffer)."""
        key = (prog_key, source)
        if key not in self._vaos:
            prog = self._program(*prog_key)
            static = source in ("static", "static_map")
            vbo = self.vbo if source == "static" else (self._flag_buffers[source][0] if static
                                                       else self.templates[source])
            inst = self.identity_inst if static else self.inst_buf
            names = ["in_pos", "in_nrm", "in_uv", "in_layer", "in_mat", "in_tint", "in_aux"]
            fmt = VERTEX_FORMAT.split()
            # Unused attributes are skipped with padding so the stride stays 56 bytes.
            parts = []
            for f, n in zip(fmt, names):
                parts.append(f if n in prog else f"{int(f[0]) * 4}x")
            attrs = [n for n in names if n in prog]
            inames = ["i_r0", "i_r1", "i_r2", "i_ca", "i_cb"]
            iparts = [("4f" if n in prog else "16x") for n in inames]
            iattrs = [n for n in inames if n in prog]
            content = [(vbo, " ".join(parts), *attrs)]
            if iattrs:
                content.append((inst, " ".join(iparts) + " /i", *iattrs))
            if static and "in_flag" in prog:
                content.append((self._flag_buffers[source][1], "1f", "in_flag"))
            self._vaos[key] = self.ctx.vertex_array(prog, content)
        return self._vaos[key]

    # -- culling ----------------------------------------------------------------------------
    def _tiles_near(self, eye: np.ndarray, radius: float) -> np.ndarray:
        """Tiles whose bounding circle comes within ``radius`` of eye (grid window lookup)."""
        t = self.tile_m
        # Tiles' geometry can stick out of their grid square (a triangle belongs to the tile
        # of its centroid): widen the window by one tile.
        i0 = int(np.floor((eye[0] - radius) / t)) - 1 - self.grid_origin[0]
        i1 = int(np.floor((eye[0] + radius) / t)) + 1 - self.grid_origin[0]
        j0 = int(np.floor((eye[1] - radius) / t)) - 1 - self.grid_origin[1]
        j1 = int(np.floor((eye[1] + radius) / t)) + 1 - self.grid_origin[1]
        g = self.tile_grid[max(i0, 0):max(i1 + 1, 0), max(j0, 0):max(j1 + 1, 0)].ravel()
        cand = g[g >= 0]
        d = np.hypot(self.tile_centre[cand, 0] - eye[0], self.tile_centre[cand, 1] - eye[1])
        return cand[d - self.tile_radius[cand] < radius]

    def _visible_tiles(self, vp: np.ndarray, eye: np.ndarray, radius: float,
                       near: np.ndarray | None = None) -> np.ndarray:
        """Indices of tiles within ``radius`` of ``eye`` whose box meets the clip volume,
        sorted front to back. ``near``: a precomputed :meth:`_tiles_near` result."""
        cand = self._tiles_near(eye, radius) if near is None else near
        if not len(cand):
            return cand
        corners = self.tile_corners[cand]  # (T, 8, 3)
        c = corners @ vp[:, :3].T + vp[:, 3]
        w = c[..., 3]
        out = ((c[..., 0] < -w).all(1) | (c[..., 0] > w).all(1) | (c[..., 1] < -w).all(1) |
               (c[..., 1] > w).all(1) | (c[..., 2] < -w).all(1) | (c[..., 2] > w).all(1))
        vis = cand[~out]
        d = np.hypot(self.tile_centre[vis, 0] - eye[0], self.tile_centre[vis, 1] - eye[1])
        return vis[np.argsort(d, kind="stable")]

    def _draw_static(self, prog_key: tuple, tiles: np.ndarray, group: int,
                     cls: int | None = None, source: str = "static") -> int:
        """Draw one group (one shading class of it, or all) of the tiles, in tile order."""
        ranges = self.mesh.group_ranges(tiles, group) if cls is None else \
            self.mesh.ranges[tiles, group, cls]
        ranges = ranges[ranges[:, 1] > 0]
        if not len(ranges):
            return 0
        # moderngl reads 5 uint32 per command (stride 20) even for arrays; the 5th is unused.
        cmd = np.zeros((len(ranges), 5), np.uint32)
        cmd[:, 0] = ranges[:, 1]
        cmd[:, 1] = 1
        cmd[:, 2] = ranges[:, 0]
        self.indirect.write(cmd.tobytes())
        self._vao(prog_key, source).render_indirect(self.indirect, moderngl.TRIANGLES,
                                                    count=len(cmd))
        return int(ranges[:, 1].sum()) // 3

    def _instance_groups(self, instances: list[Instance], eye: np.ndarray, radius: float
                         ) -> dict[str, np.ndarray]:
        """Per template kind, the (N, 20) float32 instance rows within ``radius`` of eye:
        the model matrix's top three rows (12), colour + walk phase (4), colour2 + lights (4)."""
        if not instances:
            return {}
        pos = np.array([inst.T_world_object[:2, 3] for inst in instances])
        dist = np.hypot(pos[:, 0] - eye[0], pos[:, 1] - eye[1])
        groups: dict[str, list[int]] = {}
        for k in np.flatnonzero(dist <= radius):
            kind = instances[k].kind
            if kind not in self.templates or kind.endswith(LOD_SUFFIX):
                raise InputError(f"instance {instances[k].uid}: unknown kind {kind!r}; valid: "
                                 f"{', '.join(sorted(t for t in self.templates if not t.endswith(LOD_SUFFIX)))}")
            if dist[k] > self.cfg.instance_lod_m and kind + LOD_SUFFIX in self.templates:
                kind += LOD_SUFFIX
            groups.setdefault(kind, []).append(int(k))
        out = {}
        for kind, idx in groups.items():
            rows = np.empty((len(idx), 20), np.float32)
            for n, i in enumerate(idx):
                inst = instances[i]
                rows[n, 0:12] = inst.T_world_object[:3, :4].ravel()
                rows[n, 12:15] = inst.color
                rows[n, 15] = inst.phase
                rows[n, 16:19] = inst.color2
                rows[n, 19] = 1.0 if inst.lights else 0.0
            out[kind] = rows
        return out

    def _draw_instances(self, prog_key: tuple, groups: dict[str, np.ndarray],
                        vp: np.ndarray | None = None) -> int:
        tris = 0
        for kind, rows in groups.items():
            if vp is not None:  # frustum-cull by bounding sphere centre (+ radius slack)
                c = rows[:, [3, 7, 11]].astype(np.float64)
                h = c @ vp[:, :3].T + vp[:, 3]
                r = self.template_radius[kind]
                keep = (h[:, 0] > -h[:, 3] - 3 * r) & (h[:, 0] < h[:, 3] + 3 * r) & \
                    (h[:, 3] > -r)
                rows = rows[keep]
            if not len(rows):
                continue
            if rows.nbytes > self.inst_buf.size:
                self.inst_buf.orphan(rows.nbytes * 2)
            self.inst_buf.write(rows.tobytes())
            self._vao(prog_key, kind).render(moderngl.TRIANGLES, instances=len(rows))
            tris += len(rows) * self.template_vertices[kind] // 3
        return tris

    # -- shadows ----------------------------------------------------------------------------
    def _update_shadows(self, cond: Condition, eye: np.ndarray) -> None:
        """(Re-)render the static sun shadow map around ``eye`` when the sun or the foliage
        changed or the car left the map's central area."""
        sun = cond.sun_direction
        lit = cond.sun_elevation_deg > 0.5 and cond.shadow_strength > 0 and cond.sun_intensity > 0
        if not lit:
            return
        key = (tuple(np.round(sun, 6)), round(cond.foliage_density, 4))
        ctx = self.ctx
        if self._shadow_key != key or np.linalg.norm(eye[:2] - self._shadow_centre[:2]) > \
                self.cfg.shadow_recentre_m:
            e = self.cfg.shadow_extent_m / 2
            c = np.array([eye[0], eye[1], float(self.town.ground_height(eye[0], eye[1]))])
            corners = np.array([[c[0] + sx * e, c[1] + sy * e, c[2] + z] for sx in (-1, 1)
                                for sy in (-1, 1) for z in (-5.0, 35.0)])
            vp = _look_ortho(-sun, c, corners, margin=200.0)
            self.shadow_vp = vp
            depth_range = 2.0 / abs(vp[2, 2]) if vp[2, 2] != 0 else 1.0
            self._shadow_bias = 0.08 / depth_range
            # Casters up to the map's corners plus long low-sun shadows reaching in.
            tiles = self._tiles_in_ortho(vp, c, e * 1.5 + 150.0)
            self.shadow_fbo.use()
            ctx.viewport = (0, 0, self.cfg.shadow_map_size, self.cfg.shadow_map_size)
            self.shadow_fbo.clear(depth=1.0)
            ctx.disable(moderngl.CULL_FACE)
            ctx.polygon_offset = (1.5, 2.0)
            self._depth_pass_static(vp, tiles, cond, lidar=False, lod_eye=c)  # far: coarse casters
            ctx.polygon_offset = (0.0, 0.0)
            self._shadow_key = key
            self._shadow_centre = c

    def _tiles_in_ortho(self, vp: np.ndarray, eye: np.ndarray, radius: float) -> np.ndarray:
        cand = self._tiles_near(eye, radius)
        c = self.tile_corners[cand] @ vp[:3, :3].T + vp[:3, 3]
        out = ((c[..., 0] < -1).all(1) | (c[..., 0] > 1).all(1) | (c[..., 1] < -1).all(1) |
               (c[..., 1] > 1).all(1))
        return cand[~out]

    def _depth_pass_static(self, vp: np.ndarray, tiles: np.ndarray, cond: Condition,
                           lidar: bool, view_z: np.ndarray | None = None,
                           origin: np.ndarray | None = None, lod_eye: np.ndarray | None = None,
                           detail_radius_m: float | None = None) -> int:
        """Draw static tiles with the depth (shadow) or LiDAR program. With ``lod_eye`` the
        camera's level-of-detail rules apply (details near only, low-polygon far crowns);
        without, everything is drawn at full detail (the rarely rendered shadow map)."""
        tris = 0
        base = (("LIDAR", "1"),) if lidar else ()
        if lod_eye is not None:
            d = np.linalg.norm(self.tile_centre[tiles, :2] - lod_eye[:2], axis=1) - \
                self.tile_radius[tiles]
        else:
            d = np.zeros(len(tiles))
        dr = self.cfg.detail_radius_m if detail_radius_m is None else detail_radius_m
        passes = [(GROUP_MAIN, tiles), (GROUP_DETAIL, tiles[d < dr])]
        if cond.foliage_density < 0.9:
            passes.append((GROUP_BRANCH, tiles[d < self.cfg.branch_radius_m]))
        if cond.foliage_density > 0.0:
            near = d < self.cfg.foliage_lod_m
            passes += [(GROUP_FOLIAGE, tiles[near]), (GROUP_FOLIAGE_FAR, tiles[~near])]
        for group, tl in passes:
            if not len(tl):
                continue
            foliage = group in (GROUP_FOLIAGE, GROUP_FOLIAGE_FAR) and cond.foliage_density < 0.95
            key = ("depth", base + ((("FOLIAGE", "1"),) if foliage else ()))
            prog = self._program(*key)
            _uniform(prog, "u_vp").write(vp.T.astype(np.float32).tobytes())
            if "u_density" in prog:
                prog["u_density"] = float(cond.foliage_density)
            if view_z is not None and "u_view_z" in prog:
                _uniform(prog, "u_view_z").write(view_z.astype(np.float32).tobytes())
            if origin is not None and "u_origin" in prog:
                _uniform(prog, "u_origin").write(origin.astype(np.float32).tobytes())
            self.tex.use(0)
            tris += self._draw_static(key, tl, group)
        return tris

    # -- main entry -------------------------------------------------------------------------
    def _flags(self, cond: Condition) -> tuple[tuple[str, str], ...]:
        f = []
        if cond.night:
            f.append(("NIGHT", "1"))
        if cond.snow_coverage > 0:
            f.append(("SNOW", "1"))
        if cond.wet_road > 0:
            f.append(("WET", "1"))
        return tuple(f)

    def _scene_uniforms(self, cond: Condition, eye: np.ndarray, T_world_body: np.ndarray
                        ) -> dict[str, bytes | int | float]:
        """Every scene uniform of one frame and camera (values as bytes or scalars), computed
        once and written to each program that declares it."""
        f4 = lambda v: np.asarray(v, np.float32).tobytes()  # noqa: E731
        sun_on = cond.sun_elevation_deg > -2.0
        # Near the horizon the sun dims through more air (its colour comes from the preset).
        sun_col = cond.sun_color * cond.sun_intensity * (1.0 if sun_on else 0.0) * \
            float(np.clip(np.sin(np.radians(cond.sun_elevation_deg)) * 6, 0, 1))
        amb = np.asarray(cond.ambient_color) * cond.ambient_intensity
        vals: dict[str, bytes | int | float] = {
            "u_cam": f4(eye), "u_sun_dir": f4(cond.sun_direction), "u_sun_col": f4(sun_col),
            "u_shadow_strength": cond.shadow_strength if cond.sun_elevation_deg > 0.5 else 0.0,
            "u_amb": f4(amb),
            "u_sky_zen": f4(cond.sky_zenith_color), "u_sky_hor": f4(cond.sky_horizon_color),
            "u_cloud": cond.cloud_cover,
            "u_cloud_col": f4(np.asarray(cond.sky_horizon_color) * 0.6 + 0.4 * amb),
            "u_fog": cond.fog_density + self.cfg.haze_density,
            "u_fog_col": f4(cond.fog_color if cond.fog_density > 0 else cond.sky_horizon_color),
            "u_snow": cond.snow_coverage, "u_wet": cond.wet_road,
            "u_density": cond.foliage_density, "u_window_frac": cond.window_light_fraction,
            "u_bias": self._shadow_bias, "u_light_vp": f4(self.shadow_vp.T),
        }
        pal = np.zeros((4, 3), np.float32)
        cols = np.asarray(cond.foliage_colors, np.float32)[:4]
        pal[: len(cols)] = np.sqrt(np.clip(cols, 0, None))  # palette is linear; shader squares
        vals["u_foliage"], vals["u_n_foliage"] = pal.tobytes(), len(cols)
        if cond.night:
            n = 0
            pos = np.zeros((16, 3), np.float32)
            if self.light_tree is not None and self.cfg.max_lights > 0:
                k = min(self.cfg.max_lights, len(self.town.street_lights))
                d, idx = self.light_tree.query(eye, k=k)
                idx = np.atleast_1d(idx)[np.atleast_1d(d) < self.cfg.light_radius_m]
                n = len(idx)
                pos[:n] = self.town.street_lights[idx]
            vals["u_n_lights"], vals["u_light_pos"] = n, pos.tobytes()
            vals["u_light_col"] = f4(cond.street_light_color * cond.street_light_intensity)
            R, t = T_world_body[:3, :3], T_world_body[:3, 3]
            vals["u_head_pos"] = f4([R @ np.array([2.3, s_, 0.7]) + t for s_ in (0.7, -0.7)])
            hd = R @ np.array([1.0, 0.0, -0.06])
            vals["u_head_dir"] = f4(hd / np.linalg.norm(hd))
            vals["u_head_col"] = f4(kelvin_to_rgb(4500.0) * cond.headlight_intensity)
        return vals

    def _apply_uniforms(self, prog: moderngl.Program, vals: dict[str, bytes | int | float]) -> None:
        # Member lookup by name is a linear scan in moderngl: cache each program's uniforms.
        members = self._members.get(id(prog))
        if members is None:
            members = self._members[id(prog)] = {k: m for k in prog if isinstance(m := prog[k], moderngl.Uniform)}
        for k, v in vals.items():
            u = members.get(k)
            if u is not None:
                if isinstance(v, bytes):
                    u.write(v)
                else:
                    u.value = v

    def render(self, T_world_body: np.ndarray, condition: Condition, instances: list[Instance],
               frame_seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Images of every camera at body pose ``T_world_body`` (4,4).

        Returns camera name -> (rgb (H,W,3) uint8, depth (H,W) float32 optical z in metres,
        +inf for sky). Deterministic in (pose, condition, instances, frame_seed).
        """
        T_wb = np.asarray(T_world_body, float)
        if T_wb.shape != (4, 4) or not np.isfinite(T_wb).all():
            raise InputError("render: T_world_body must be a finite (4, 4) matrix")
        with self.ctx:  # several renderers may live in one process: make ours current
            return self._render(T_wb, condition, instances, frame_seed)

    def _render(self, T_wb: np.ndarray, condition: Condition, instances: list[Instance],
                frame_seed: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        eye_body = T_wb[:3, 3]
        self._update_shadows(condition, eye_body)
        groups = self._instance_groups(instances, eye_body, self.cfg.instance_radius_m)
        out = {}
        stats = {"triangles": 0, "tiles": 0}
        for ci, (name, tgt) in enumerate(self.targets.items()):
            self._draw_view(tgt, T_wb, condition, [(0, groups)], stats)
            H, W = tgt.info.height, tgt.info.width
            rgb = self._post(condition, tgt, np.random.default_rng([int(frame_seed) & 0xFFFFFFFF, ci]))
            depth = np.frombuffer(tgt.depth.read(), np.float32).reshape(H, W).copy()
            if tgt.lens is not None:
                depth = tgt.lens.apply(depth, cv2.INTER_NEAREST)
            out[name] = (rgb, depth)
        self.last_stats = stats
        return out

    def change_mask(self, T_world_body: np.ndarray, condition: Condition, instances: list[Instance],
                    map_instances: list[Instance]) -> dict[str, np.ndarray]:
        """The change mask of every camera at body pose ``T_world_body``: camera name -> (H, W) uint8
        of change-mask bits (sim/town/changes.py): CHANGED_NOW where the surface seen belongs to
        something the map did not see, CHANGED_MAP where the surface the map would show along that
        pixel (its town, ``map_instances``: its parked cars and this trial's moving objects) has
        changed or gone. The town must be a changed one (``Town.changed``); ``instances`` as for
        :meth:`render`. Outside the mask the camera image equals the mapped town's render at the
        same pose, condition and frame seed up to what crosses pixels: automatic exposure, lens
        fog, the shadows changed objects cast."""
        change = self.town.change
        if change is None:
            raise InputError("change mask: the renderer's town has no map changes (Town.changed)")
        T_wb = np.asarray(T_world_body, float)
        if T_wb.shape != (4, 4) or not np.isfinite(T_wb).all():
            raise InputError("change mask: T_world_body must be a finite (4, 4) matrix")
        with self.ctx:
            if not self._flag_buffers:
                per_vertex = lambda f: np.repeat(f.astype(np.float32), 3).tobytes()  # noqa: E731
                self._flag_buffers["static"] = (self.vbo, self.ctx.buffer(per_vertex(change.now_flags)))
                self._flag_buffers["static_map"] = (self.ctx.buffer(np.ascontiguousarray(change.map_vertices).tobytes()),
                                                    self.ctx.buffer(per_vertex(change.map_flags)))
            eye = T_wb[:3, 3]
            self._update_shadows(condition, eye)
            out = {}
            stats = {"triangles": 0, "tiles": 0}
            for name, tgt in self.targets.items():
                bits = None
                for source, objs in (("static", instances), ("static_map", map_instances)):
                    by_flag: dict[int, list[Instance]] = {}
                    for inst in objs:
                        by_flag.setdefault(int(inst.changed), []).append(inst)
                    groups = [(f, self._instance_groups(v, eye, self.cfg.instance_radius_m))
                              for f, v in sorted(by_flag.items())]
                    flag = self._draw_view(tgt, T_wb, condition, groups, stats, source, mask=True)
                    bits = flag if bits is None else bits | flag
                assert bits is not None
                out[name] = bits if tgt.lens is None else tgt.lens.apply(bits, cv2.INTER_NEAREST)
            return out

    def _mask_target(self, tgt: _CameraTarget) -> moderngl.Framebuffer:
        if tgt.mask_fbo is None:
            W, H = int(tgt.info.width), int(tgt.info.height)
            tgt.flag = self.ctx.texture((W, H), 1, dtype="f4")
            tgt.mask_fbo = self.ctx.framebuffer([self.ctx.texture((W, H), 4, dtype="f2"),
                                                 self.ctx.texture((W, H), 1, dtype="f4"), tgt.flag],
                                                self.ctx.depth_renderbuffer((W, H)))
        return tgt.mask_fbo

    def _draw_view(self, tgt: _CameraTarget, T_wb: np.ndarray, condition: Condition,
                   groups: list[tuple[int, dict[str, np.ndarray]]], stats: dict[str, int],
                   source: str = "static", mask: bool = False) -> np.ndarray:
        """Draw one camera's view into its target (the mask target with ``mask``): instance groups
        (each with its change-mask bits), static tiles of ``source`` ("static"; "static_map": the
        mapped town's mesh), and, without ``mask``, the sky. Returns the (H, W) uint8 bits with
        ``mask``, else an empty array."""
        ctx = self.ctx
        flags = self._flags(condition) + ((("MASK", "1"),) if mask else ())
        dense = condition.foliage_density >= 0.95
        cam = tgt.info
        T_wc = T_wb @ np.asarray(cam.T_body_camera, float)
        view = np.linalg.inv(T_wc)
        vp = tgt.proj @ view
        eye = T_wc[:3, 3]
        W, H = cam.width, cam.height
        fbo = self._mask_target(tgt) if mask else tgt.fbo
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.depth_func = "<"
        ctx.front_face = "cw"  # image rows run down the framebuffer, which mirrors winding
        self.tex.use(0)
        self.shadow_tex.use(1)
        tiles = self._visible_tiles(vp, eye, self.cfg.cull_radius_m)
        d_tile = np.linalg.norm(self.tile_centre[tiles, :2] - eye[:2], axis=1) - \
            self.tile_radius[tiles]
        stats["tiles"] += len(tiles)
        passes = [(GROUP_MAIN, tiles, flags, True),
                  (GROUP_DETAIL, tiles[d_tile < self.cfg.detail_radius_m], flags, True)]
        if condition.foliage_density < 0.9:
            passes.append((GROUP_BRANCH, tiles[d_tile < self.cfg.branch_radius_m], flags, True))
        if condition.foliage_density > 0.0:
            # Full crowns are drawn opaque and back-face culled (cheap, early depth test);
            # sparse crowns are alpha-cut and two-sided. Far tiles use low-polygon crowns.
            ff = flags if dense else flags + (("FOLIAGE", "1"),)
            near = d_tile < self.cfg.foliage_lod_m
            passes.append((GROUP_FOLIAGE, tiles[near], ff, dense))
            passes.append((GROUP_FOLIAGE_FAR, tiles[~near], ff, dense))
        uni = self._scene_uniforms(condition, eye, T_wb)
        uni["u_vp"] = vp.T.astype(np.float32).tobytes()
        uni["u_view_z"] = view[2].astype(np.float32).tobytes()

        def main_program(pass_flags: tuple) -> tuple:
            key = ("main", pass_flags)
            self._apply_uniforms(self._program(*key), uni)
            return key

        # Dynamic objects first: they are near and occlude (early depth rejection), then
        # per group buildings, other objects, and the ground last (mostly hidden).
        ctx.enable(moderngl.CULL_FACE)
        for bits, grp in groups:
            key = main_program(flags + (("INSTANCED", "1"), ("CLASS", str(CLASS_OBJECT))))
            if mask:
                _uniform(self._program(*key), "u_flag").value = float(bits)
            stats["triangles"] += self._draw_instances(key, grp, vp)
        for group, tl, pass_flags, cull in passes:
            (ctx.enable if cull else ctx.disable)(moderngl.CULL_FACE)
            for cls in (CLASS_BUILDING, CLASS_OTHER, CLASS_GROUND):
                if self.mesh.ranges[tl, group, cls, 1].any():
                    key = main_program(pass_flags + (("CLASS", str(cls)),))
                    stats["triangles"] += self._draw_static(key, tl, group, cls, source)
        if mask:  # no sky: its pixels keep the cleared 0
            ctx.disable(moderngl.CULL_FACE)
            assert tgt.flag is not None
            flag = np.frombuffer(tgt.flag.read(), np.float32).reshape(H, W)
            return np.rint(flag).astype(np.uint8)
        # Sky behind everything (depth test at the far plane).
        ctx.disable(moderngl.CULL_FACE)
        ctx.depth_func = "<="
        sp = self.sky_prog
        inv_p = np.linalg.inv(tgt.proj)
        # World ray direction for NDC (x, y) on the far plane, as a 3x3 on (x, y, 1).
        M = inv_p[:3, [0, 1, 3]] + inv_p[:3, [2]] * np.array([[0, 0, 1]])
        _uniform(sp, "u_ray").write((T_wc[:3, :3] @ M).T.astype(np.float32).tobytes())
        self._apply_uniforms(sp, uni)
        self.sky_vao.render(moderngl.TRIANGLES)
        ctx.depth_func = "<"
        return np.zeros((0, 0), np.uint8)

    # -- post-processing ----------------------------------------------------------------------
    def exposure_gain(self, cond: Condition, hdr: np.ndarray) -> float:
        """Exposure multiplier: 2^EV (times a base) or, with auto exposure, the gain that brings
        the mean display brightness of the frame (metered on a 4x subsample) to the target."""
        gain = 2.0 ** cond.exposure_ev * 0.6
        if not cond.auto_exposure:
            return gain
        lum = hdr[::4, ::4] @ np.array([0.2126, 0.7152, 0.0722], np.float32)
        for _ in range(4):  # fixed point: scale until the mean display brightness hits target
            m = float(_display(lum * gain).mean())
            gain *= float(np.clip((cond.auto_exposure_target / max(m, 1e-4)) ** 2.2, 0.25, 4.0))
        return float(np.clip(gain, 0.02, 60.0))

    def _noise(self, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
        """Standard normal noise of ``shape``: a seeded random window of a fixed pool of 2^21
        samples (drawing 200k fresh normals per frame costs more than rendering details)."""
        n = int(np.prod(shape))
        if self._noise_pool is None or len(self._noise_pool) < 2 * n:
            self._noise_pool = np.random.default_rng(0x5EED).standard_normal(
                max(1 << 21, 4 * n), dtype=np.float32)
        start = int(rng.integers(0, len(self._noise_pool) - n))
        return self._noise_pool[start:start + n].reshape(shape)

    def _post(self, cond: Condition, tgt: _CameraTarget, rng: np.random.Generator) -> np.ndarray:
        """HDR linear RGB -> display uint8 (H,W,3): exposure, ACES tone curve + 2.2 gamma (one
        lookup table), lens fog (blur + veil + glow), cos^4 vignetting, Gaussian sensor noise
        (seeded; stronger at high gain and in bright pixels, like shot noise). numpy/cv2:
        on llvmpipe a full-screen shader with these texture reads costs more."""
        W, H = tgt.info.width, tgt.info.height
        # The driver converts half floats to float32 while reading (cheaper than numpy).
        hdr = np.frombuffer(tgt.fbo.read(components=3, attachment=0, dtype="f4"),
                            np.float32).reshape(H, W, 3)
        hdr = np.clip(hdr, 0.0, _HDR_MAX)  # also maps NaN to 0
        if tgt.lens is not None:  # through the lens first: the sensor's pixels take the rest
            hdr = tgt.lens.apply(hdr)
            H, W = hdr.shape[:2]
        gain = self.exposure_gain(cond, hdr)
        x = hdr * np.float32(gain)
        glow = None
        if cond.lens_fog > 0:
            k = cond.lens_fog
            blur = cv2.GaussianBlur(x, (0, 0), sigmaX=1.0 + 0.012 * W * k)
            glow = cv2.GaussianBlur(np.clip(x - 1.0, 0.0, None), (0, 0), sigmaX=0.05 * W)
            x = (1 - 0.9 * k) * x + 0.9 * k * blur
        d = _display(x)
        if glow is not None:
            k = cond.lens_fog
            d = d * (1 - 0.45 * k) + np.float32(0.72 * 0.45 * k) + np.minimum(glow, 1.0) * (0.6 * k)
        if cond.vignetting > 0:
            d *= 1.0 - np.float32(cond.vignetting) * tgt.falloff
        if cond.sensor_noise_std > 0:
            amp = cond.sensor_noise_std * float(np.sqrt(np.clip(gain / 0.6, 1.0, 25.0)))
            d += np.float32(amp) * self._noise(d.shape, rng) * np.sqrt(np.clip(d, 0.02, 1.0))
        return (np.clip(d, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    # -- depth views for the LiDAR -----------------------------------------------------------
    def depth_views(self, T_world_views: list[np.ndarray], K: np.ndarray, size: tuple[int, int],
                    condition: Condition, instances: list[Instance], radius_m: float,
                    detail_radius_m: float | None = None) -> np.ndarray:
        """Render pinhole views (optical frames T_world_view (4,4)) with intrinsics K at
        size (W, H): returns (V, H, W, 2) float32 (optical z m or +inf, LiDAR reflectivity)."""
        with self.ctx:
            return self._depth_views(T_world_views, K, size, condition, instances, radius_m,
                                     detail_radius_m)

    def _depth_views(self, T_world_views: list[np.ndarray], K: np.ndarray, size: tuple[int, int],
                     condition: Condition, instances: list[Instance], radius_m: float,
                     detail_radius_m: float | None) -> np.ndarray:
        W, H = size
        key = (W, H)
        if getattr(self, "_lidar_key", None) != key:
            self._lidar_tex = self.ctx.texture((W, H), 2, dtype="f4")
            self._lidar_fbo = self.ctx.framebuffer([self._lidar_tex], self.ctx.depth_renderbuffer((W, H)))
            self._lidar_key = key
        cam = CameraInfo("lidar_view", W, H, np.asarray(K, float), np.eye(4))
        P = projection_matrix(cam, self.cfg.near_m, self.cfg.far_m)
        ctx = self.ctx
        out = np.empty((len(T_world_views), H, W, 2), np.float32)
        origin = T_world_views[0][:3, 3]
        groups = self._instance_groups(instances, origin, radius_m + 10.0)
        near = self._tiles_near(origin, radius_m)
        tris = 0
        for v, T in enumerate(T_world_views):
            view = np.linalg.inv(T)
            vp = P @ view
            self._lidar_fbo.use()
            ctx.viewport = (0, 0, W, H)
            self._lidar_fbo.clear(np.inf, 0.0, 0.0, 0.0, depth=1.0)
            ctx.enable(moderngl.DEPTH_TEST)
            ctx.depth_func = "<"
            ctx.disable(moderngl.CULL_FACE)
            tiles = self._visible_tiles(vp, T[:3, 3], radius_m, near)
            tris += self._depth_pass_static(vp, tiles, condition, lidar=True, view_z=view[2],
                                            origin=T[:3, 3], lod_eye=T[:3, 3],
                                            detail_radius_m=detail_radius_m)
            key_l = ("depth", (("LIDAR", "1"), ("INSTANCED", "1")))
            prog = self._program(*key_l)
            _uniform(prog, "u_vp").write(vp.T.astype(np.float32).tobytes())
            _uniform(prog, "u_view_z").write(view[2].astype(np.float32).tobytes())
            if "u_origin" in prog:
                _uniform(prog, "u_origin").write(T[:3, 3].astype(np.float32).tobytes())
            tris += self._draw_instances(key_l, groups, vp)
            out[v] = np.frombuffer(self._lidar_tex.read(), np.float32).reshape(H, W, 2)
        self.last_stats = {"lidar_triangles": tris}
        return out

    def release(self) -> None:
        """Free the GL context (the renderer is unusable afterwards)."""
        self.ctx.release()
