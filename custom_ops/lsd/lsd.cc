// Line Segment Detector (LSD), written for sofi-edge from the published
// algorithm: R. Grompone von Gioi, J. Jakubowicz, J.-M. Morel, G. Randall,
// "LSD: a Line Segment Detector", Image Processing On Line 2 (2012) and
// "LSD: A Fast Line Segment Detector with a False Detection Control",
// IEEE PAMI 32(4), 2010.
//
// Every step runs in double precision and in the order the articles give,
// because the models were trained on segments from that algorithm and a
// different summation or visiting order changes which pixels get grouped.
//
// The target is pylsd-nova 1.2.1, which bundles LSD version 1.5, not the 1.6
// that the IPOL article documents. Comparing outputs on photos and random
// synthetic images showed four places where 1.5 differs from the article, and
// this file follows 1.5 in each (marked "LSD 1.5"): the sub-sampled size is
// floor(scale * size), the number of tests has no factor 11 for the tried
// precisions, alignment is a strict comparison, and the lowest gradient bin
// is never visited as a seed.
//
// Plain C ABI (see lsd.h): lsd_detect() returns a malloc'd [N, 5] buffer of
// x1, y1, x2, y2, width in input-image pixels (origin at the centre of pixel
// (0, 0), x = column, y = row); lsd_free() frees it.

#include "lsd.h"

#include <algorithm>
#include <cfloat>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <new>
#include <vector>

// Bit-for-bit agreement needs every a*b+c rounded twice, as written: no fused
// multiply-add. GCC in ISO mode (-std=c++17) already does not contract.
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(_MSC_VER)
#pragma fp_contract(off)
#endif

namespace {

struct TooLarge {};  // the (sub-sampled) image exceeds what int coordinates address

constexpr double kNotDef = -1024.0;  // marks pixels whose level-line angle is undefined
constexpr double kPi = 3.14159265358979323846;
constexpr double kTwoPi = 6.28318530717958647692;
constexpr double kThreeHalvesPi = 4.71238898038468985769;
constexpr double kLn10 = 2.30258509299404568402;
constexpr int64_t kMaxPixels = int64_t(1) << 31;  // coordinates are stored as int
// Up-sampling may grow the image to at most this many pixels (or to the input's own count, if that is
// more): each sub-sampled pixel costs ~30 bytes of working arrays, so scale 64 on a 724x724 image
// asked for ~70 GB, which overcommit may grant and the OOM killer then take back.
constexpr int64_t kMaxUpsampledPixels = int64_t(1) << 27;

// Relative comparison for the few places where the articles treat values
// that differ only by rounding as equal (vertical rectangle sides, an
// underflowing binomial term).
bool nearly_equal(double a, double b) {
  if (a == b) return true;
  const double diff = std::fabs(a - b);
  double big = std::max(std::fabs(a), std::fabs(b));
  if (big < DBL_MIN) big = DBL_MIN;
  return diff / big <= 100.0 * DBL_EPSILON;
}

double dist(double x1, double y1, double x2, double y2) {
  return std::sqrt((x2 - x1) * (x2 - x1) + (y2 - y1) * (y2 - y1));
}

// Absolute angle difference folded to [0, pi].
double angle_diff(double a, double b) {
  a -= b;
  while (a <= -kPi) a += kTwoPi;
  while (a > kPi) a -= kTwoPi;
  return a < 0.0 ? -a : a;
}

// Signed angle difference folded to (-pi, pi].
double angle_diff_signed(double a, double b) {
  a -= b;
  while (a <= -kPi) a += kTwoPi;
  while (a > kPi) a -= kTwoPi;
  return a;
}

// ---------------------------------------------------------------- sub-sampling

// Normalised Gaussian over the taps of `k`, centred at `mean` (tap units).
void gaussian_kernel(std::vector<double>& k, double sigma, double mean) {
  double sum = 0.0;
  for (size_t i = 0; i < k.size(); ++i) {
    const double v = (double(i) - mean) / sigma;
    k[i] = std::exp(-0.5 * v * v);
    sum += k[i];
  }
  if (sum >= 0.0)
    for (double& v : k) v /= sum;
}

// Index of tap position j in [0, n) with symmetric (mirror) reflection of
// period 2n, as the article's sub-sampler specifies.
int64_t reflect(int64_t j, int64_t n) {
  const int64_t period = 2 * n;
  j %= period;
  if (j < 0) j += period;
  if (j >= n) j = period - 1 - j;
  return j;
}

// Gaussian anti-aliasing followed by sampling at `scale`: separable, x then
// y. sigma = sigma_scale / scale when shrinking, so the filter matches the
// new Nyquist limit. Output size floor(scale * size) (LSD 1.5; 1.6 uses ceil),
// possibly 0 for a tiny image.
std::vector<double> gaussian_sample(const double* in, int64_t w, int64_t h, double scale,
                                    double sigma_scale, int64_t* out_w, int64_t* out_h) {
  const double fw = std::floor(double(w) * scale), fh = std::floor(double(h) * scale);
  if (fw >= double(kMaxPixels) || fh >= double(kMaxPixels)) throw TooLarge();  // int(sw) below must fit
  const int64_t nw = int64_t(fw), nh = int64_t(fh);
  *out_w = nw;
  *out_h = nh;
  if (nw <= 0 || nh <= 0) return {};
  if (nw * nh > kMaxPixels || nw * h > kMaxPixels) throw TooLarge();
  if (nw * nh > std::max(w * h, kMaxUpsampledPixels)) throw TooLarge();
  const double sigma = scale < 1.0 ? sigma_scale / scale : sigma_scale;
  const double prec = 3.0;  // kernel truncated where it falls below 10^-prec
  const double half_d = std::ceil(sigma * std::sqrt(2.0 * prec * std::log(10.0)));
  if (!(half_d < double(kMaxPixels))) throw TooLarge();
  const int64_t half = int64_t(half_d);
  const int64_t taps = 1 + 2 * half;
  if (double(nw) * double(taps) > double(kMaxPixels)) throw TooLarge();
  std::vector<double> kernel(static_cast<size_t>(taps));

  // x pass: [h, w] -> [h, nw], with each output column's taps and source
  // columns prepared once so that the image is read row by row
  std::vector<double> col_kernel(static_cast<size_t>(nw * taps));
  std::vector<int64_t> col_src(static_cast<size_t>(nw * taps));
  for (int64_t x = 0; x < nw; ++x) {
    const double xx = double(x) / scale;
    const int64_t xc = int64_t(std::floor(xx + 0.5));
    gaussian_kernel(kernel, sigma, double(half) + xx - double(xc));
    for (int64_t i = 0; i < taps; ++i) {
      col_kernel[size_t(x * taps + i)] = kernel[size_t(i)];
      col_src[size_t(x * taps + i)] = reflect(xc - half + i, w);
    }
  }
  std::vector<double> aux(size_t(nw * h));
  for (int64_t y = 0; y < h; ++y) {
    const double* row = in + y * w;
    double* dst = aux.data() + y * nw;
    for (int64_t x = 0; x < nw; ++x) {
      const double* k = col_kernel.data() + x * taps;
      const int64_t* src = col_src.data() + x * taps;
      double sum = 0.0;
      for (int64_t i = 0; i < taps; ++i) sum += row[src[i]] * k[i];
      dst[x] = sum;
    }
  }

  // y pass: [h, nw] -> [nh, nw]; rows accumulate tap by tap, which keeps each
  // pixel's summation order (tap 0 first) while reading memory row-wise.
  std::vector<double> out(size_t(nw * nh), 0.0);
  for (int64_t y = 0; y < nh; ++y) {
    const double yy = double(y) / scale;
    const int64_t yc = int64_t(std::floor(yy + 0.5));
    gaussian_kernel(kernel, sigma, double(half) + yy - double(yc));
    double* dst = out.data() + y * nw;
    for (int64_t i = 0; i < taps; ++i) {
      const double* row = aux.data() + reflect(yc - half + i, h) * nw;
      const double k = kernel[size_t(i)];
      for (int64_t x = 0; x < nw; ++x) dst[x] += row[x] * k;
    }
  }
  return out;
}

// ------------------------------------------------------ level-line field

struct Field {
  int w = 0, h = 0;
  std::vector<double> angle;    // [h, w] level-line angle or kNotDef
  std::vector<double> modgrad;  // [h, w] gradient norm
  std::vector<int32_t> order;   // defined pixels, strongest gradient bin first
};

// Gradient with the 2x2 mask (value at the centre of the 2x2 block, hence the
// half-pixel offset added to the output), level-line angle, and the
// pseudo-ordering: pixels bucketed into n_bins bins of gradient norm over
// [0, max_grad], visited from the top bin down, column by column in a bin.
// Bin 0 never seeds a region (LSD 1.5); with the default parameters it lies
// below the gradient threshold anyway (255 / 1024 < 5.2).
void level_lines(const double* img, int w, int h, double threshold, int n_bins, double max_grad,
                 Field* f) {
  const size_t n = size_t(w) * size_t(h);
  f->w = w;
  f->h = h;
  f->angle.assign(n, kNotDef);
  f->modgrad.assign(n, 0.0);
  std::vector<int32_t> bin(n, -1);
  std::vector<int64_t> count(size_t(n_bins) + 1, 0);
  for (int y = 0; y + 1 < h; ++y) {
    const double* r0 = img + size_t(y) * w;
    const double* r1 = r0 + w;
    for (int x = 0; x + 1 < w; ++x) {
      const double com1 = r1[x + 1] - r0[x];  // D - A
      const double com2 = r0[x + 1] - r1[x];  // B - C
      const double gx = com1 + com2;
      const double gy = com1 - com2;
      const double norm = std::sqrt((gx * gx + gy * gy) / 4.0);
      const size_t adr = size_t(y) * w + x;
      f->modgrad[adr] = norm;
      // non-finite input gives an undefined angle rather than poisoning the bins
      if (!(norm > threshold) || !std::isfinite(norm)) continue;
      f->angle[adr] = std::atan2(gx, -gy);
      double b = norm * double(n_bins) / max_grad;
      const int32_t i = b >= double(n_bins) ? n_bins - 1 : int32_t(b);
      bin[adr] = i;
      ++count[size_t(i)];
    }
  }
  // counting sort, descending bins; stable in column-major scan order
  std::vector<int64_t> start(size_t(n_bins), 0);
  int64_t acc = 0;
  for (int i = n_bins - 1; i >= 1; --i) {
    start[size_t(i)] = acc;
    acc += count[size_t(i)];
  }
  f->order.resize(size_t(acc));
  for (int x = 0; x + 1 < w; ++x)
    for (int y = 0; y + 1 < h; ++y) {
      const size_t adr = size_t(y) * w + x;
      if (bin[adr] >= 1) f->order[size_t(start[size_t(bin[adr])]++)] = int32_t(adr);
    }
}

// Angle `a` strictly within `prec` of `theta`, both in [-pi, pi]. Strict as in
// LSD 1.5: in refinement a two-pixel neighbourhood gives a tolerance exactly
// equal to their angle difference, and `<=` would then keep the second pixel.
inline bool aligned_angle(double a, double theta, double prec) {
  if (a == kNotDef) return false;
  theta -= a;
  if (theta < 0.0) theta = -theta;
  if (theta > kThreeHalvesPi) {
    theta -= kTwoPi;
    if (theta < 0.0) theta = -theta;
  }
  return theta < prec;
}

// ---------------------------------------------------------------- NFA

// log(Gamma(x)), Lanczos approximation (accurate for small x).
double log_gamma_lanczos(double x) {
  static const double q[7] = {75122.6331530, 80916.6278952, 36308.2951477, 8687.24529705,
                              1168.92649479, 83.8676043424, 2.50662827511};
  double a = (x + 0.5) * std::log(x + 5.5) - (x + 5.5);
  double b = 0.0;
  for (int n = 0; n < 7; ++n) {
    a -= std::log(x + double(n));
    b += q[n] * std::pow(x, double(n));
  }
  return a + std::log(b);
}

// log(Gamma(x)), Windschitl's approximation (accurate for large x).
double log_gamma_windschitl(double x) {
  return 0.918938533204673 + (x - 0.5) * std::log(x) - x +
         0.5 * x * std::log(x * std::sinh(1.0 / x) + 1.0 / (810.0 * std::pow(x, 6.0)));
}

double log_gamma(double x) { return x > 15.0 ? log_gamma_windschitl(x) : log_gamma_lanczos(x); }

// -log10(NFA) of k aligned points among n with probability p, where
// NFA = N_tests * binomial tail B(n, k, p). The tail is summed from its first
// term until the remaining terms (bounded by a geometric series) are below
// 10% of the result, as the article does.
double nfa(int64_t n, int64_t k, double p, double log_nt) {
  if (n == 0 || k == 0) return -log_nt;
  if (n == k) return -log_nt - double(n) * std::log10(p);
  const double p_term = p / (1.0 - p);
  const double log1term = log_gamma(double(n) + 1.0) - log_gamma(double(k) + 1.0) -
                          log_gamma(double(n - k) + 1.0) + double(k) * std::log(p) +
                          double(n - k) * std::log(1.0 - p);
  double term = std::exp(log1term);
  if (nearly_equal(term, 0.0)) {
    if (double(k) > double(n) * p) return -log1term / kLn10 - log_nt;
    return -log_nt;
  }
  double bin_tail = term;
  const double tolerance = 0.1;
  for (int64_t i = k + 1; i <= n; ++i) {
    const double bin_term = double(n - i + 1) * (1.0 / double(i));
    const double mult_term = bin_term * p_term;
    term *= mult_term;
    bin_tail += term;
    if (bin_term < 1.0) {
      const double err =
          term * ((1.0 - std::pow(mult_term, double(n - i + 1))) / (1.0 - mult_term) - 1.0);
      if (err < tolerance * std::fabs(-std::log10(bin_tail) - log_nt) * bin_tail) break;
    }
  }
  return -std::log10(bin_tail) - log_nt;
}

// ---------------------------------------------------------------- rectangles

struct Rect {
  double x1, y1, x2, y2;  // end points of the central line
  double width;
  double x, y;            // centre
  double theta;           // angle
  double dx, dy;          // unit vector along theta
  double prec;            // angle tolerance
  double p;               // probability of an aligned point
};

struct Point {
  int x, y;
};

// y of the segment (x1,y1)-(x2,y2) at abscissa x; a vertical side gives its
// lower (low) or upper (!low) end.
inline double side_y(double x, double x1, double y1, double x2, double y2, bool low) {
  if (nearly_equal(x1, x2)) {
    if (y1 < y2) return low ? y1 : y2;
    if (y1 > y2) return low ? y2 : y1;
    return y1;
  }
  return y1 + (x - x1) * (y2 - y1) / (x2 - x1);
}

// Counts the pixels whose centres lie in the rectangle (columns left to
// right, each between its lower and upper border) and those aligned with the
// rectangle's angle, then returns -log10(NFA).
double rect_nfa(const Rect& r, const Field& f, double log_nt) {
  double cx[4], cy[4];
  const double hw = r.width / 2.0;
  cx[0] = r.x1 - r.dy * hw;  cy[0] = r.y1 + r.dx * hw;
  cx[1] = r.x2 - r.dy * hw;  cy[1] = r.y2 + r.dx * hw;
  cx[2] = r.x2 + r.dy * hw;  cy[2] = r.y2 - r.dx * hw;
  cx[3] = r.x1 + r.dy * hw;  cy[3] = r.y1 - r.dx * hw;
  // rotate so that vertex 0 is the leftmost; then 0-1-2 is the upper border
  // and 0-3-2 the lower one
  int off;
  if (r.x1 < r.x2 && r.y1 <= r.y2) off = 0;
  else if (r.x1 >= r.x2 && r.y1 < r.y2) off = 1;
  else if (r.x1 > r.x2 && r.y1 >= r.y2) off = 2;
  else off = 3;
  double vx[4], vy[4];
  for (int i = 0; i < 4; ++i) {
    vx[i] = cx[(off + i) % 4];
    vy[i] = cy[(off + i) % 4];
  }
  int64_t pts = 0, alg = 0;
  const int64_t x_begin = int64_t(std::ceil(vx[0]));
  for (int64_t x = x_begin; double(x) <= vx[2]; ++x) {
    const double xd = double(x);
    const double ys = xd < vx[3] ? side_y(xd, vx[0], vy[0], vx[3], vy[3], true)
                                 : side_y(xd, vx[3], vy[3], vx[2], vy[2], true);
    const double ye = xd < vx[1] ? side_y(xd, vx[0], vy[0], vx[1], vy[1], false)
                                 : side_y(xd, vx[1], vy[1], vx[2], vy[2], false);
    if (x < 0 || x >= f.w) continue;
    // rows ceil(ys) .. floor(ye); NaN borders give an empty column
    const double y_first = std::ceil(ys), y_last = std::floor(ye);
    if (!(y_first <= y_last)) continue;
    const int64_t y0 = int64_t(std::max(y_first, -1.0));
    const int64_t y1 = int64_t(std::min(y_last, double(f.h))) + 1;  // y in [y0, y1)
    // clip to the image; points outside count neither as trials nor aligned
    const int64_t lo = std::max<int64_t>(y0, 0);
    const int64_t hi = std::min<int64_t>(y1, f.h);
    for (int64_t y = lo; y < hi; ++y) {
      ++pts;
      if (aligned_angle(f.angle[size_t(y) * f.w + size_t(x)], r.theta, r.prec)) ++alg;
    }
  }
  return nfa(pts, alg, r.p, log_nt);
}

// Principal direction of the region (inertia matrix weighted by gradient
// norm), oriented to agree with the region angle. Returns false for a
// degenerate region.
bool region_theta(const std::vector<Point>& reg, size_t n, double cx, double cy,
                  const Field& f, double reg_angle, double prec, double* theta) {
  double ixx = 0.0, iyy = 0.0, ixy = 0.0;
  for (size_t i = 0; i < n; ++i) {
    const double w = f.modgrad[size_t(reg[i].y) * f.w + size_t(reg[i].x)];
    ixx += (double(reg[i].y) - cy) * (double(reg[i].y) - cy) * w;
    iyy += (double(reg[i].x) - cx) * (double(reg[i].x) - cx) * w;
    ixy -= (double(reg[i].x) - cx) * (double(reg[i].y) - cy) * w;
  }
  if (nearly_equal(ixx, 0.0) && nearly_equal(iyy, 0.0) && nearly_equal(ixy, 0.0)) return false;
  const double lambda =
      0.5 * (ixx + iyy - std::sqrt((ixx - iyy) * (ixx - iyy) + 4.0 * ixy * ixy));
  double t = std::fabs(ixx) > std::fabs(iyy) ? std::atan2(lambda - ixx, ixy)
                                             : std::atan2(ixy, lambda - iyy);
  if (angle_diff(t, reg_angle) > prec) t += kPi;
  *theta = t;
  return true;
}

// Rectangle covering the region: centre = gradient-weighted mean, axis =
// principal direction, extent = projections of the points.
bool region_rect(const std::vector<Point>& reg, size_t n, const Field& f, double reg_angle,
                 double prec, double p, Rect* r) {
  double x = 0.0, y = 0.0, sum = 0.0;
  for (size_t i = 0; i < n; ++i) {
    const double w = f.modgrad[size_t(reg[i].y) * f.w + size_t(reg[i].x)];
    x += double(reg[i].x) * w;
    y += double(reg[i].y) * w;
    sum += w;
  }
  if (!(sum > 0.0) || nearly_equal(sum, 0.0)) return false;
  x /= sum;
  y /= sum;
  double theta;
  if (!region_theta(reg, n, x, y, f, reg_angle, prec, &theta)) return false;
  const double dx = std::cos(theta), dy = std::sin(theta);
  double l_min = 0.0, l_max = 0.0, w_min = 0.0, w_max = 0.0;
  for (size_t i = 0; i < n; ++i) {
    const double l = (double(reg[i].x) - x) * dx + (double(reg[i].y) - y) * dy;
    const double w = -(double(reg[i].x) - x) * dy + (double(reg[i].y) - y) * dx;
    if (l > l_max) l_max = l;
    if (l < l_min) l_min = l;
    if (w > w_max) w_max = w;
    if (w < w_min) w_min = w;
  }
  // huge gray levels can overflow the inertia sums; such a region is dropped
  if (!std::isfinite(x) || !std::isfinite(y) || !std::isfinite(theta) ||
      !std::isfinite(w_max - w_min) || !std::isfinite(l_max - l_min))
    return false;
  r->x1 = x + l_min * dx;
  r->y1 = y + l_min * dy;
  r->x2 = x + l_max * dx;
  r->y2 = y + l_max * dy;
  r->width = w_max - w_min;
  r->x = x;
  r->y = y;
  r->theta = theta;
  r->dx = dx;
  r->dy = dy;
  r->prec = prec;
  r->p = p;
  if (r->width < 1.0) r->width = 1.0;  // a region is at least one pixel wide
  return true;
}

// ---------------------------------------------------------------- detector

struct Detector {
  const Field& f;
  double prec, p, log_nt, log_eps, density_th;
  std::vector<uint8_t> used;  // [h, w]
  std::vector<Point> reg;
  size_t reg_size = 0;
  double reg_angle = 0.0;

  Detector(const Field& field, double prec_, double p_, double log_nt_, double log_eps_,
           double density_th_)
      : f(field), prec(prec_), p(p_), log_nt(log_nt_), log_eps(log_eps_),
        density_th(density_th_), used(size_t(field.w) * size_t(field.h), 0),
        reg(size_t(field.w) * size_t(field.h)) {}

  // Breadth-first growth over 8-neighbours whose angle is within `tol` of the
  // running region angle (mean of unit vectors, updated at each addition).
  void grow(int x, int y, double tol) {
    reg_size = 1;
    reg[0] = {x, y};
    reg_angle = f.angle[size_t(y) * f.w + size_t(x)];
    double sdx = std::cos(reg_angle), sdy = std::sin(reg_angle);
    used[size_t(y) * f.w + size_t(x)] = 1;
    for (size_t i = 0; i < reg_size; ++i) {
      const int px = reg[i].x, py = reg[i].y;
      for (int xx = px - 1; xx <= px + 1; ++xx) {
        if (xx < 0 || xx >= f.w) continue;
        for (int yy = py - 1; yy <= py + 1; ++yy) {
          if (yy < 0 || yy >= f.h) continue;
          const size_t adr = size_t(yy) * f.w + size_t(xx);
          if (used[adr]) continue;
          const double a = f.angle[adr];
          if (!aligned_angle(a, reg_angle, tol)) continue;
          used[adr] = 1;
          reg[reg_size++] = {xx, yy};
          sdx += std::cos(a);
          sdy += std::sin(a);
          reg_angle = std::atan2(sdy, sdx);
        }
      }
    }
  }

  double density(const Rect& r) const {
    return double(reg_size) / (dist(r.x1, r.y1, r.x2, r.y2) * r.width);
  }

  // Shrinks the region around its seed (radius x0.75 per step) until the
  // rectangle is dense enough. Removed pixels become available again.
  bool reduce_radius(Rect* r) {
    double d = density(*r);
    if (d >= density_th) return true;
    const double xc = reg[0].x, yc = reg[0].y;
    double rad = std::max(dist(xc, yc, r->x1, r->y1), dist(xc, yc, r->x2, r->y2));
    while (d < density_th) {
      rad *= 0.75;
      for (size_t i = 0; i < reg_size; ++i) {
        if (dist(xc, yc, reg[i].x, reg[i].y) > rad) {
          used[size_t(reg[i].y) * f.w + size_t(reg[i].x)] = 0;
          reg[i] = reg[reg_size - 1];
          --reg_size;
          --i;
        }
      }
      if (reg_size < 2) return false;
      if (!region_rect(reg, reg_size, f, reg_angle, prec, p, r)) return false;
      d = density(*r);
    }
    return true;
  }

  // Density refinement: regrow from the seed with a tolerance estimated from
  // the angle spread near the seed, then shrink the radius if still sparse.
  bool refine(Rect* r) {
    if (density(*r) >= density_th) return true;
    const int xc = reg[0].x, yc = reg[0].y;
    const double ang_c = f.angle[size_t(yc) * f.w + size_t(xc)];
    double sum = 0.0, s_sum = 0.0;
    int64_t n = 0;
    for (size_t i = 0; i < reg_size; ++i) {
      used[size_t(reg[i].y) * f.w + size_t(reg[i].x)] = 0;
      if (dist(xc, yc, reg[i].x, reg[i].y) < r->width) {
        const double ad = angle_diff_signed(f.angle[size_t(reg[i].y) * f.w + size_t(reg[i].x)],
                                            ang_c);
        sum += ad;
        s_sum += ad * ad;
        ++n;
      }
    }
    if (n == 0) return false;
    const double mean = sum / double(n);
    const double tau = 2.0 * std::sqrt((s_sum - 2.0 * mean * sum) / double(n) + mean * mean);
    grow(xc, yc, tau);
    if (reg_size < 2) return false;
    if (!region_rect(reg, reg_size, f, reg_angle, prec, p, r)) return false;
    if (density(*r) < density_th) return reduce_radius(r);
    return true;
  }

  // Tries finer precisions, thinner rectangles and shifted sides, keeping any
  // variant that lowers the NFA; stops as soon as the rectangle is meaningful.
  double improve(Rect* rec) const {
    const double delta = 0.5, delta_2 = delta / 2.0;
    double log_nfa = rect_nfa(*rec, f, log_nt);
    if (log_nfa > log_eps) return log_nfa;
    auto attempt = [&](Rect& r) {
      const double v = rect_nfa(r, f, log_nt);
      if (v > log_nfa) {
        log_nfa = v;
        *rec = r;
      }
    };
    // Five halvings of the angle tolerance.
    auto finer = [&] {
      Rect r = *rec;
      for (int n = 0; n < 5; ++n) {
        r.p /= 2.0;
        r.prec = r.p * kPi;
        attempt(r);
      }
    };
    // Five thinnings by delta: side 0 keeps the centre line, +1 / -1 moves one long side in.
    auto thinner = [&](double side) {
      Rect r = *rec;
      for (int n = 0; n < 5; ++n) {
        if (r.width - delta >= 0.5) {
          r.x1 += side * (-r.dy * delta_2);
          r.y1 += side * (r.dx * delta_2);
          r.x2 += side * (-r.dy * delta_2);
          r.y2 += side * (r.dx * delta_2);
          r.width -= delta;
          attempt(r);
        }
      }
    };
    finer();
    for (const double side : {0.0, 1.0, -1.0}) {
      if (log_nfa > log_eps) return log_nfa;
      thinner(side);
    }
    if (log_nfa > log_eps) return log_nfa;
    finer();
    return log_nfa;
  }
};

void run(const double* img, int64_t w, int64_t h, const LsdParams& prm, std::vector<double>* out) {
  std::vector<double> scaled;
  const double* work = img;
  int64_t sw = w, sh = h;
  if (prm.scale != 1.0) {
    scaled = gaussian_sample(img, w, h, prm.scale, prm.sigma_scale, &sw, &sh);
    work = scaled.data();
  }
  const double prec = kPi * prm.ang_th / 180.0;
  const double p = prm.ang_th / 180.0;
  const double rho = prm.quant / std::sin(prec);  // gradient below this is quantisation noise
  if (sw < 1 || sh < 1) return;  // sub-sampled to nothing
  Field f;
  level_lines(work, int(sw), int(sh), rho, prm.n_bins, prm.max_grad, &f);
  std::vector<double>().swap(scaled);

  // number of tests: every rectangle, (sw*sh)^(5/2); LSD 1.5 does not add the
  // factor 11 for the precisions tried that 1.6 has
  const double log_nt = 5.0 * (std::log10(double(sw)) + std::log10(double(sh))) / 2.0;
  const int64_t min_reg_size = int64_t(-log_nt / std::log10(p));

  Detector det(f, prec, p, log_nt, prm.log_eps, prm.density_th);
  for (const int32_t adr : f.order) {
    if (det.used[size_t(adr)]) continue;
    det.grow(int(adr % f.w), int(adr / f.w), prec);
    if (int64_t(det.reg_size) < min_reg_size) continue;
    Rect rec;
    if (!region_rect(det.reg, det.reg_size, f, det.reg_angle, prec, p, &rec)) continue;
    if (!det.refine(&rec)) continue;
    const double log_nfa = det.improve(&rec);
    if (log_nfa <= prm.log_eps) continue;
    // gradient values sit at the centre of each 2x2 block: shift by half a
    // pixel, then map back to the input image's pixel grid
    double seg[5] = {rec.x1 + 0.5, rec.y1 + 0.5, rec.x2 + 0.5, rec.y2 + 0.5, rec.width};
    if (prm.scale != 1.0)
      for (double& v : seg) v /= prm.scale;
    out->insert(out->end(), seg, seg + 5);
  }
}

}  // namespace

extern "C" {

int lsd_detect(const double* image, int64_t width, int64_t height, const LsdParams* params,
               double** segments, int64_t* count) {
  if (segments == nullptr || count == nullptr) return LSD_INVALID_ARGUMENT;
  *segments = nullptr;
  *count = 0;
  if (image == nullptr || params == nullptr || width <= 0 || height <= 0)
    return LSD_INVALID_ARGUMENT;
  const LsdParams& p = *params;
  if (!(p.scale > 0.0) || !(p.sigma_scale > 0.0) || !(p.quant > 0.0) || !(p.ang_th > 0.0) ||
      !(p.ang_th < 180.0) || !(p.density_th >= 0.0) || !(p.density_th <= 1.0) ||
      p.n_bins <= 0 || !(p.max_grad > 0.0) || !std::isfinite(p.scale) ||
      !std::isfinite(p.sigma_scale) || !std::isfinite(p.quant) || !std::isfinite(p.max_grad) ||
      !std::isfinite(p.log_eps))
    return LSD_INVALID_ARGUMENT;
  if (width > INT32_MAX || height > INT32_MAX || width * height > kMaxPixels)
    return LSD_TOO_LARGE;
  try {
    std::vector<double> out;
    run(image, width, height, p, &out);
    const int64_t n = int64_t(out.size() / 5);
    if (n > 0) {
      double* buf = static_cast<double*>(std::malloc(out.size() * sizeof(double)));
      if (buf == nullptr) return LSD_OUT_OF_MEMORY;
      std::memcpy(buf, out.data(), out.size() * sizeof(double));
      *segments = buf;
    }
    *count = n;
    return LSD_OK;
  } catch (const std::bad_alloc&) {
    return LSD_OUT_OF_MEMORY;
  } catch (const TooLarge&) {
    return LSD_TOO_LARGE;
  } catch (...) {
    return LSD_INTERNAL_ERROR;
  }
}

void lsd_free(double* segments) { std::free(segments); }

const char* lsd_error_string(int code) {
  switch (code) {
    case LSD_OK: return "ok";
    case LSD_INVALID_ARGUMENT: return "invalid argument";
    case LSD_OUT_OF_MEMORY: return "out of memory";
    case LSD_TOO_LARGE: return "image too large";
    default: return "internal error";
  }
}

}  // extern "C"
