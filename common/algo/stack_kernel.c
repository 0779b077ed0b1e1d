/* The paper's ReLU stacks (input layer, `depth` hidden layers of `width` units, linear output layer),
 * forward and backward for E members at once, in one call each; with a negative slope s > 0 the
 * activation is a leaky ReLU (max(a, s a)), whose units cannot die; with `norm` every hidden layer's
 * pre-activation is normalised over its units before the activation (layer normalisation without gain
 * or bias: (a - mean) / sqrt(var + 1e-5), PyTorch's LayerNorm with elementwise_affine=False).
 *
 * Why C: a 16-unit layer at batch 64-128 is a few thousand multiply-adds, less work than one PyTorch
 * op's dispatch; MKL's batched products and autograd cost 3-5 us per layer and op, this loop a few
 * hundred nanoseconds (docs/benchmarks.md, "Learner update"). Python calls it through ctypes
 * (common/algo/stack_kernel.py), which compiles it on first use and falls back to the PyTorch ops
 * when it cannot.
 *
 * Layout (float32, C-contiguous, the fused storage of common.algo.networks.EnsembleMLP):
 *   x (E, B, n_in); w_in (E, n_in, W); b_in (E, 1, W); w_h (L, E, W, W); b_h (L, E, 1, W);
 *   w_out (E, W, n_out); b_out (E, 1, n_out); acts (L + 1, E, B, W): each hidden layer's output
 *   after its activation (acts[0] is the input layer's); rec (L + 1, E, B, 17): with `norm`, each row's
 *   16 normalised pre-activations z and its 1 / sqrt(var + eps) (what the backward needs besides acts:
 *   a ReLU's output has lost the z below 0, through which the mean and variance still pass gradient);
 *   y (E, B, n_out). W is 16, the paper's width (one
 *   SIMD vector per row; at 32 and 64 units MKL's products are faster than these loops, measured, so
 *   the Python side uses the kernel for W = 16 only).
 * Rows of 16 floats are GCC/Clang vectors: the compiler maps them onto the machine's SIMD registers.
 */
#include <string.h>
#include <stddef.h>

typedef float vf __attribute__((vector_size(64), aligned(4)));  /* 16 floats, unaligned access ok */
typedef int vi __attribute__((vector_size(64), aligned(4)));
/* The activation and its gradient in one: a where h > 0, else s * a (a leaky ReLU of negative slope s;
 * ReLU when `leaky` is 0). Forward passes h = a; backward passes the layer's output as h, whose sign is
 * its input's for s >= 0. `leaky` is a constant at every call (the public functions below dispatch on
 * s == 0 once), so the ReLU build is the same code, and the same bits, as without the slope. */
static inline __attribute__((always_inline)) vf gate(float s, int leaky, vf a, vf h) {
    const vf z = {0};
    const vi m = (vi)(h > z);
    vf r = (vf)((vi)a & m);
    if (leaky) r += s * (vf)((vi)a & ~m);
    return r;
}
/* Ask for memory a layer or two before it is needed: between two passes of a stack the learner
 * touches megabytes (the other networks, their activations, Adam's moments), so a stack's weights
 * come from L3 or memory, and 50 layers of 1 kB waiting on one miss after another cost more than
 * the arithmetic (measured: 181 us instead of 54 for mu' after 4 MB of other traffic). */
static inline __attribute__((always_inline)) void prefetch(const void *p, size_t bytes, int write) {
    for (size_t o = 0; o < bytes; o += 64) {
        if (write) __builtin_prefetch((const char *)p + o, 1, 3); else __builtin_prefetch((const char *)p + o, 0, 3);
    }
}
#define LD(p) (*(const vf *)(p))
#define ST(p, v) (*(vf *)(p) = (v))

/* Where a vector of 16 floats is one register (AVX-512, 32 registers) the 16 -> 16 layers below keep
 * a layer's 16 weight rows in registers for the whole batch. Without AVX-512 a 16-float vector is
 * two registers, 16 of them would take every register twice over, and GCC spilled them on every use
 * (an AVX2 machine: 13 GFLOP/s); there the same loops run on halves of 8 floats (`v8`), with the
 * weight rows read from L1 at each use and four rows' accumulators (8 registers) held. */
#if !defined(__AVX512F__)
typedef float v8 __attribute__((vector_size(32), aligned(4)));
typedef int v8i __attribute__((vector_size(32), aligned(4)));
#define LD8(p) (*(const v8 *)(p))
#define ST8(p, v) (*(v8 *)(p) = (v))
static inline __attribute__((always_inline)) v8 gate8(float s, int leaky, v8 a, v8 h) {
    const v8 z = {0};
    const v8i m = (v8i)(h > z);
    v8 r = (v8)((v8i)a & m);
    if (leaky) r += s * (v8)((v8i)a & ~m);
    return r;
}
#endif

/* the input layer: y = relu(x @ w + bias) for one member; x (B, n_in) any n_in, w (n_in, 16) */
static inline __attribute__((always_inline)) void dense_in(int B, int n_in, const float *x, const float *w,
        const float *bias, float *y, float s, int leaky) {
#if !defined(__AVX512F__)
    for (int b = 0; b < B; b++) {
        v8 al = LD8(bias), ah = LD8(bias + 8);
        const float *xb = x + (size_t)b * n_in;
        for (int k = 0; k < n_in; k++) { al += xb[k] * LD8(w + (size_t)k * 16); ah += xb[k] * LD8(w + (size_t)k * 16 + 8); }
        ST8(y + (size_t)b * 16, gate8(s, leaky, al, al)); ST8(y + (size_t)b * 16 + 8, gate8(s, leaky, ah, ah));
    }
#else
    for (int b = 0; b < B; b++) {
        vf acc = LD(bias);
        const float *xb = x + (size_t)b * n_in;
        for (int k = 0; k < n_in; k++) acc += xb[k] * LD(w + (size_t)k * 16);
        ST(y + (size_t)b * 16, gate(s, leaky, acc, acc));
    }
#endif
}

/* the 16 -> 16 layer, four rows at a time */
static inline __attribute__((always_inline)) void dense16(int B, const float *x, const float *w,
        const float *bias, float *y, float s, int leaky) {
#if !defined(__AVX512F__)
    const v8 bl = LD8(bias), bh = LD8(bias + 8);
    int r = 0;
    for (; r + 4 <= B; r += 4) {
        v8 a0l = bl, a0h = bh, a1l = bl, a1h = bh, a2l = bl, a2h = bh, a3l = bl, a3h = bh;
        const float *x0 = x + (size_t)r * 16;
        for (int k = 0; k < 16; k++) {
            const v8 wl = LD8(w + 16 * k), wh = LD8(w + 16 * k + 8);
            a0l += x0[k] * wl; a0h += x0[k] * wh; a1l += x0[16 + k] * wl; a1h += x0[16 + k] * wh;
            a2l += x0[32 + k] * wl; a2h += x0[32 + k] * wh; a3l += x0[48 + k] * wl; a3h += x0[48 + k] * wh;
        }
        float *y0 = y + (size_t)r * 16;
        ST8(y0, gate8(s, leaky, a0l, a0l)); ST8(y0 + 8, gate8(s, leaky, a0h, a0h));
        ST8(y0 + 16, gate8(s, leaky, a1l, a1l)); ST8(y0 + 24, gate8(s, leaky, a1h, a1h));
        ST8(y0 + 32, gate8(s, leaky, a2l, a2l)); ST8(y0 + 40, gate8(s, leaky, a2h, a2h));
        ST8(y0 + 48, gate8(s, leaky, a3l, a3l)); ST8(y0 + 56, gate8(s, leaky, a3h, a3h));
    }
    for (; r < B; r++) {
        v8 al = bl, ah = bh;
        for (int k = 0; k < 16; k++) {
            al += x[(size_t)r * 16 + k] * LD8(w + 16 * k); ah += x[(size_t)r * 16 + k] * LD8(w + 16 * k + 8);
        }
        ST8(y + (size_t)r * 16, gate8(s, leaky, al, al)); ST8(y + (size_t)r * 16 + 8, gate8(s, leaky, ah, ah));
    }
#else
    vf wr[16];
    for (int k = 0; k < 16; k++) wr[k] = LD(w + 16 * k);
    const vf bv = LD(bias);
    int b = 0;
    for (; b + 4 <= B; b += 4) {
        vf a0 = bv, a1 = bv, a2 = bv, a3 = bv;
        const float *x0 = x + (size_t)b * 16;
        for (int k = 0; k < 16; k++) {
            a0 += x0[k] * wr[k]; a1 += x0[16 + k] * wr[k]; a2 += x0[32 + k] * wr[k]; a3 += x0[48 + k] * wr[k];
        }
        float *y0 = y + (size_t)b * 16;
        ST(y0, gate(s, leaky, a0, a0)); ST(y0 + 16, gate(s, leaky, a1, a1));
        ST(y0 + 32, gate(s, leaky, a2, a2)); ST(y0 + 48, gate(s, leaky, a3, a3));
    }
    for (; b < B; b++) {
        vf a = bv;
        for (int k = 0; k < 16; k++) a += x[(size_t)b * 16 + k] * wr[k];
        ST(y + (size_t)b * 16, gate(s, leaky, a, a));
    }
#endif
}

/* y = x @ w + bias, small n_out (output layer): x (B, n), w (n, n_out) */
static void dense_out(int B, int n, int n_out, const float *x, const float *w, const float *bias, float *y) {
    for (int b = 0; b < B; b++)
        for (int j = 0; j < n_out; j++) {
            float s = bias[j];
            for (int k = 0; k < n; k++) s += x[(size_t)b * n + k] * w[(size_t)k * n_out + j];
            y[(size_t)b * n_out + j] = s;
        }
}

/* Layer normalisation and the activation, in place on the B rows of 16 pre-activations of one layer;
 * with rec (not NULL) each row's z and 1 / sqrt(var + eps) into its 17 floats. */
#define LN_EPS 1e-5f
#define REC 17
/* norm_back: the normalisation's backward, in place: d holds the gradient at the normalised values z
 * (already through the activation); it becomes the gradient at the pre-activation,
 * (d - mean(d) - z mean(d z)) / sqrt(var + eps). */
#if !defined(__AVX512F__)  /* rows as two halves of 8 floats (see dense16), summed in registers */
static inline __attribute__((always_inline)) float hsum8(v8 v) {
    v = v + __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3);
    v = v + __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5);
    v = v + __builtin_shufflevector(v, v, 1, 0, 3, 2, 5, 4, 7, 6);
    return v[0];
}
static inline __attribute__((always_inline)) void norm_act(int B, float *y, float *rec, float s, int leaky) {
    for (int b = 0; b < B; b++) {
        float *r = y + (size_t)b * 16;
        const v8 lo = LD8(r), hi = LD8(r + 8);
        const float mean = hsum8(lo + hi) * (1.f / 16);
        const v8 cl = lo - mean, ch = hi - mean;
        const float inv = 1.f / __builtin_sqrtf(hsum8(cl * cl + ch * ch) * (1.f / 16) + LN_EPS);
        const v8 zl = cl * inv, zh = ch * inv;
        if (rec) { float *o = rec + (size_t)b * REC; ST8(o, zl); ST8(o + 8, zh); o[16] = inv; }
        ST8(r, gate8(s, leaky, zl, zl)); ST8(r + 8, gate8(s, leaky, zh, zh));
    }
}
static inline __attribute__((always_inline)) void norm_back(int B, float *d, const float *rec) {
    for (int b = 0; b < B; b++) {
        float *g = d + (size_t)b * 16;
        const float *z = rec + (size_t)b * REC;
        const v8 gl = LD8(g), gh = LD8(g + 8), zl = LD8(z), zh = LD8(z + 8);
        const float m1 = hsum8(gl + gh) * (1.f / 16), m2 = hsum8(gl * zl + gh * zh) * (1.f / 16);
        ST8(g, z[16] * (gl - m1 - zl * m2)); ST8(g + 8, z[16] * (gh - m1 - zh * m2));
    }
}
#else
static inline __attribute__((always_inline)) float hsum(vf v) {  /* a tree over the 16 lanes */
    v = v + __builtin_shufflevector(v, v, 8, 9, 10, 11, 12, 13, 14, 15, 0, 1, 2, 3, 4, 5, 6, 7);
    v = v + __builtin_shufflevector(v, v, 4, 5, 6, 7, 0, 1, 2, 3, 12, 13, 14, 15, 8, 9, 10, 11);
    v = v + __builtin_shufflevector(v, v, 2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9, 14, 15, 12, 13);
    return v[0] + v[1];
}
static inline __attribute__((always_inline)) void norm_act(int B, float *y, float *rec, float s, int leaky) {
    for (int b = 0; b < B; b++) {
        float *r = y + (size_t)b * 16;
        const vf a = LD(r);
        const vf c = a - hsum(a) * (1.f / 16);
        const float inv = 1.f / __builtin_sqrtf(hsum(c * c) * (1.f / 16) + LN_EPS);
        const vf z = c * inv;
        if (rec) { ST(rec + (size_t)b * REC, z); rec[(size_t)b * REC + 16] = inv; }
        ST(r, gate(s, leaky, z, z));
    }
}
static inline __attribute__((always_inline)) void norm_back(int B, float *d, const float *rec) {
    for (int b = 0; b < B; b++) {
        float *g = d + (size_t)b * 16;
        const float *zr = rec + (size_t)b * REC;
        const vf gv = LD(g), z = LD(zr);
        const float m1 = hsum(gv) * (1.f / 16), m2 = hsum(gv * z) * (1.f / 16);
        ST(g, zr[16] * (gv - m1 - z * m2));
    }
}
#endif

/* acts NULL (no gradient wanted): two scratch buffers of B * W floats take turns instead, so a
 * target network's pass keeps no 50-layer record that would push the learner's data out of cache.
 * x_stride: floats between the members' inputs (B * n_in; 0 when every member reads the same x).
 * Es: the members in the weights' storage, of which the first E are computed (the actor's step needs
 * Q_1 alone); activations and gradients hold the E computed. */
static inline __attribute__((always_inline)) void forward_impl(int E, int Es, int B, int n_in, int W, int L,
        int n_out, long x_stride, const float *x, const float *w_in, const float *b_in, const float *w_h,
        const float *b_h, const float *w_out, const float *b_out, float *acts, float *nrec, float *y,
        float *scratch, float s, int leaky, int norm) {
    const size_t act = (size_t)B * W;
    /* with norm the products leave their sums as they are (a gate of slope 1 is the identity) and
     * norm_act applies the activation after the normalisation */
    const float sd = norm ? 1.f : s;
    const int ld = norm ? 1 : leaky;
    for (int e = 0; e < E; e++) {
#define OUT(l) (acts ? acts + ((size_t)(l) * E + e) * act : scratch + ((l) & 1) * act)
#define NREC(l) (acts && nrec ? nrec + ((size_t)(l) * E + e) * B * REC : (float *)0)
        const float *xe = x + (size_t)e * x_stride;
        dense_in(B, n_in, xe, w_in + (size_t)e * n_in * W, b_in + (size_t)e * W, OUT(0), sd, ld);
        if (norm) norm_act(B, OUT(0), NREC(0), s, leaky);
        prefetch(w_h + (size_t)e * W * W, sizeof(float) * W * W, 0);
        if (L > 1) prefetch(w_h + ((size_t)Es + e) * W * W, sizeof(float) * W * W, 0);
        for (int l = 0; l < L; l++) {
            const float *w = w_h + ((size_t)l * Es + e) * W * W, *bb = b_h + ((size_t)l * Es + e) * W;
            if (l + 2 < L) {
                prefetch(w_h + ((size_t)(l + 2) * Es + e) * W * W, sizeof(float) * W * W, 0);
                prefetch(b_h + ((size_t)(l + 2) * Es + e) * W, sizeof(float) * W, 0);
            }
            if (acts && l + 2 <= L) prefetch(OUT(l + 2), sizeof(float) * act, 1);
            dense16(B, OUT(l), w, bb, OUT(l + 1), sd, ld);
            if (norm) norm_act(B, OUT(l + 1), NREC(l + 1), s, leaky);
        }
        dense_out(B, W, n_out, OUT(L), w_out + (size_t)e * W * n_out, b_out + (size_t)e * n_out, y + (size_t)e * B * n_out);
#undef OUT
#undef NREC
    }
}

/* slope: the hidden layers' negative slope (0: ReLU, the paper's stacks); norm: layer normalisation
 * before each activation, nrec (with acts) its record for the backward (rec, in the layout above) */
void stack_forward(int E, int Es, int B, int n_in, int W, int L, int n_out, long x_stride, const float *x,
                   const float *w_in, const float *b_in, const float *w_h, const float *b_h,
                   const float *w_out, const float *b_out, float *acts, float *y, float *scratch, float slope,
                   int norm, float *nrec) {
#define FWD(s, leaky, nm) forward_impl(E, Es, B, n_in, W, L, n_out, x_stride, x, w_in, b_in, w_h, b_h, w_out, b_out, \
                                       acts, nrec, y, scratch, s, leaky, nm)
    /* two builds: the paper's ReLU stack, and one for a slope or the normalisation (norm a runtime
     * flag: its branches are per layer, and a gate of slope 0 in the leaky build is ReLU's) */
    if (slope == 0.f && !norm) FWD(0.f, 0, 0); else FWD(slope, 1, norm);
#undef FWD
}

/* the input layer's weights: gw = h^T d, gb = sum_b d; h (B, n_in), d (B, 16) */
static void grad_w_in(int B, int n_in, const float *h, const float *d, float *gw, float *gb) {
    memset(gw, 0, sizeof(float) * (size_t)n_in * 16);
#if !defined(__AVX512F__)
    v8 sl = {0}, sh = {0};
    for (int b = 0; b < B; b++) {
        const float *hb = h + (size_t)b * n_in;
        const v8 dl = LD8(d + (size_t)b * 16), dh = LD8(d + (size_t)b * 16 + 8);
        sl += dl; sh += dh;
        for (int k = 0; k < n_in; k++) {
            float *g = gw + (size_t)k * 16;
            ST8(g, LD8(g) + hb[k] * dl); ST8(g + 8, LD8(g + 8) + hb[k] * dh);
        }
    }
    ST8(gb, sl); ST8(gb + 8, sh);
#else
    vf s = {0};
    for (int b = 0; b < B; b++) {
        const float *hb = h + (size_t)b * n_in;
        const vf dv = LD(d + (size_t)b * 16);
        s += dv;
        for (int k = 0; k < n_in; k++) ST(gw + (size_t)k * 16, LD(gw + (size_t)k * 16) + hb[k] * dv);
    }
    ST(gb, s);
#endif
}
static inline __attribute__((always_inline)) void grad_w16(int B, const float *h, const float *d, float *gw, float *gb) {
#if !defined(__AVX512F__)  /* two rows of gw (4 registers) at a time over the batch, d from L1 */
    v8 sl = {0}, sh = {0};
    for (int b = 0; b < B; b++) { sl += LD8(d + (size_t)b * 16); sh += LD8(d + (size_t)b * 16 + 8); }
    ST8(gb, sl); ST8(gb + 8, sh);
    for (int k = 0; k < 16; k += 2) {
        v8 g0l = {0}, g0h = {0}, g1l = {0}, g1h = {0};
        for (int b = 0; b < B; b++) {
            const v8 dl = LD8(d + (size_t)b * 16), dh = LD8(d + (size_t)b * 16 + 8);
            const float h0 = h[(size_t)b * 16 + k], h1 = h[(size_t)b * 16 + k + 1];
            g0l += h0 * dl; g0h += h0 * dh; g1l += h1 * dl; g1h += h1 * dh;
        }
        ST8(gw + 16 * k, g0l); ST8(gw + 16 * k + 8, g0h); ST8(gw + 16 * (k + 1), g1l); ST8(gw + 16 * (k + 1) + 8, g1h);
    }
#else
    vf g[16] = {{0}}; vf s = {0};
    for (int b = 0; b < B; b++) {
        const vf dv = LD(d + (size_t)b * 16);
        const float *hb = h + (size_t)b * 16;
        s += dv;
        for (int k = 0; k < 16; k++) g[k] += hb[k] * dv;
    }
    for (int k = 0; k < 16; k++) ST(gw + 16 * k, g[k]);
    ST(gb, s);
#endif
}

/* the input's gradient: dx = d @ w^T (scalar dot products; only the actor's step asks for it) */
static void grad_x_in(int B, int n_in, int n_out, const float *d, const float *w, float *dx) {
    for (int b = 0; b < B; b++)
        for (int k = 0; k < n_in; k++) {
            float s = 0.f;
            for (int j = 0; j < n_out; j++) s += d[(size_t)b * n_out + j] * w[(size_t)k * n_out + j];
            dx[(size_t)b * n_in + k] = s;
        }
}
/* the 16 -> 16 layer: dx[b,:] = mask(h[b,:]) * sum_j d[b,j] w[:,j] (w^T rows, four rows at a time) */
static inline __attribute__((always_inline)) void grad_x16(int B, const float *d, const float *w, const float *h, float *dx,
        float s, int leaky) {
#if !defined(__AVX512F__)
    float t[256];  /* w^T: row j is column j of w */
    for (int j = 0; j < 16; j++) for (int k = 0; k < 16; k++) t[16 * j + k] = w[16 * k + j];
    int r = 0;
    for (; r + 4 <= B; r += 4) {
        v8 a0l = {0}, a0h = {0}, a1l = {0}, a1h = {0}, a2l = {0}, a2h = {0}, a3l = {0}, a3h = {0};
        const float *d0 = d + (size_t)r * 16;
        for (int j = 0; j < 16; j++) {
            const v8 wl = LD8(t + 16 * j), wh = LD8(t + 16 * j + 8);
            a0l += d0[j] * wl; a0h += d0[j] * wh; a1l += d0[16 + j] * wl; a1h += d0[16 + j] * wh;
            a2l += d0[32 + j] * wl; a2h += d0[32 + j] * wh; a3l += d0[48 + j] * wl; a3h += d0[48 + j] * wh;
        }
        const float *h0 = h + (size_t)r * 16; float *o = dx + (size_t)r * 16;
        ST8(o, gate8(s, leaky, a0l, LD8(h0))); ST8(o + 8, gate8(s, leaky, a0h, LD8(h0 + 8)));
        ST8(o + 16, gate8(s, leaky, a1l, LD8(h0 + 16))); ST8(o + 24, gate8(s, leaky, a1h, LD8(h0 + 24)));
        ST8(o + 32, gate8(s, leaky, a2l, LD8(h0 + 32))); ST8(o + 40, gate8(s, leaky, a2h, LD8(h0 + 40)));
        ST8(o + 48, gate8(s, leaky, a3l, LD8(h0 + 48))); ST8(o + 56, gate8(s, leaky, a3h, LD8(h0 + 56)));
    }
    for (; r < B; r++) {
        v8 al = {0}, ah = {0};
        for (int j = 0; j < 16; j++) {
            al += d[(size_t)r * 16 + j] * LD8(t + 16 * j); ah += d[(size_t)r * 16 + j] * LD8(t + 16 * j + 8);
        }
        ST8(dx + (size_t)r * 16, gate8(s, leaky, al, LD8(h + (size_t)r * 16)));
        ST8(dx + (size_t)r * 16 + 8, gate8(s, leaky, ah, LD8(h + (size_t)r * 16 + 8)));
    }
#else
    vf wt[16];
    for (int j = 0; j < 16; j++) for (int k = 0; k < 16; k++) wt[j][k] = w[16 * k + j];
    const vf zero = {0};
    int b = 0;
    for (; b + 4 <= B; b += 4) {
        vf a0 = zero, a1 = zero, a2 = zero, a3 = zero;
        const float *d0 = d + (size_t)b * 16;
        for (int j = 0; j < 16; j++) {
            a0 += d0[j] * wt[j]; a1 += d0[16 + j] * wt[j]; a2 += d0[32 + j] * wt[j]; a3 += d0[48 + j] * wt[j];
        }
        const float *h0 = h + (size_t)b * 16; float *o = dx + (size_t)b * 16;
        ST(o, gate(s, leaky, a0, LD(h0))); ST(o + 16, gate(s, leaky, a1, LD(h0 + 16)));
        ST(o + 32, gate(s, leaky, a2, LD(h0 + 32))); ST(o + 48, gate(s, leaky, a3, LD(h0 + 48)));
    }
    for (; b < B; b++) {
        vf a = zero;
        for (int j = 0; j < 16; j++) a += d[(size_t)b * 16 + j] * wt[j];
        ST(dx + (size_t)b * 16, gate(s, leaky, a, LD(h + (size_t)b * 16)));
    }
#endif
}
/* the output layer's input gradient: dx[b,:] = mask(h) * sum_j d[b,j] w[:, j], w (16, n_out) */
static void grad_x_out(int B, int n, int n_out, const float *d, const float *w, const float *h, float *dx, float s) {
    for (int b = 0; b < B; b++) {
        for (int k = 0; k < n; k++) {
            float v = 0.f;
            for (int j = 0; j < n_out; j++) v += d[(size_t)b * n_out + j] * w[(size_t)k * n_out + j];
            dx[(size_t)b * n + k] = h[(size_t)b * n + k] > 0.f ? v : s * v;
        }
    }
}

static inline __attribute__((always_inline)) void backward_impl(int E, int Es, int B, int n_in, int W, int L,
        int n_out, long x_stride, const float *x, const float *w_in, const float *w_h, const float *w_out,
        const float *acts, const float *nrec, const float *g, int need_x, int need_w, float *gx, float *gw_in,
        float *gb_in, float *gw_h, float *gb_h, float *gw_out, float *gb_out, float *scratch, float s, int leaky,
        int norm) {
    const size_t act = (size_t)B * W;
    float *d0 = scratch, *d1 = scratch + act;
    for (int e = 0; e < E; e++) {
        const float *ge = g + (size_t)e * B * n_out;
        const float *hl = acts + ((size_t)L * E + e) * act;
        if (need_w) {  /* output layer: gw_out = h^T g (n_out small: scalar) */
            float *gw = gw_out + (size_t)e * W * n_out, *gb = gb_out + (size_t)e * n_out;
            memset(gw, 0, sizeof(float) * W * n_out); memset(gb, 0, sizeof(float) * n_out);
            for (int b = 0; b < B; b++) for (int j = 0; j < n_out; j++) {
                const float gv = ge[(size_t)b * n_out + j];
                gb[j] += gv;
                for (int k = 0; k < W; k++) gw[(size_t)k * n_out + j] += hl[(size_t)b * W + k] * gv;
            }
        }
        grad_x_out(B, W, n_out, ge, w_out + (size_t)e * W * n_out, hl, d0, s);
        if (norm) norm_back(B, d0, nrec + ((size_t)L * E + e) * B * REC);
        for (int l = L - 1; l >= 0; l--) {
            const float *h = acts + ((size_t)l * E + e) * act, *w = w_h + ((size_t)l * Es + e) * W * W;
            if (l >= 1) {
                prefetch(w_h + ((size_t)(l - 1) * Es + e) * W * W, sizeof(float) * W * W, 0);
                prefetch(acts + ((size_t)(l - 1) * E + e) * act, sizeof(float) * act, 0);
                if (need_w) prefetch(gw_h + ((size_t)(l - 1) * E + e) * W * W, sizeof(float) * W * W, 1);
            }
            if (need_w) {
                float *gw = gw_h + ((size_t)l * E + e) * W * W, *gb = gb_h + ((size_t)l * E + e) * W;
                grad_w16(B, h, d0, gw, gb);
            }
            grad_x16(B, d0, w, h, d1, s, leaky);
            if (norm) norm_back(B, d1, nrec + ((size_t)l * E + e) * B * REC);
            float *t = d0; d0 = d1; d1 = t;
        }
        if (need_w) {
            grad_w_in(B, n_in, x + (size_t)e * x_stride, d0, gw_in + (size_t)e * n_in * W, gb_in + (size_t)e * W);
        }
        if (need_x) grad_x_in(B, n_in, W, d0, w_in + (size_t)e * n_in * W, gx + (size_t)e * B * n_in);
    }
}

void stack_backward(int E, int Es, int B, int n_in, int W, int L, int n_out, long x_stride, const float *x, const float *w_in,
                    const float *w_h, const float *w_out, const float *acts, const float *g, int need_x,
                    int need_w, float *gx, float *gw_in, float *gb_in, float *gw_h, float *gb_h,
                    float *gw_out, float *gb_out, float *scratch, float slope, int norm, const float *nrec) {
#define BWD(s, leaky, nm) backward_impl(E, Es, B, n_in, W, L, n_out, x_stride, x, w_in, w_h, w_out, acts, nrec, g, \
                                        need_x, need_w, gx, gw_in, gb_in, gw_h, gb_h, gw_out, gb_out, scratch, s, leaky, nm)
    if (slope == 0.f && !norm) BWD(0.f, 0, 0); else BWD(slope, 1, norm);
#undef BWD
}
