// ViSP's model-based edge tracker (vpMbEdgeTracker, moving edges) on a batch of still images,
// each from its own start pose: the reference that benchmarks/visp_mbt.py compares
// jaxvs.edges.refine against.
//
// For every image the tracker is initialised at the given start pose (initFromPose: the moving
// edges are sampled along the visible model lines and matched once, within the search range),
// then track() is called track_calls times on the same image; the pose after each call and the
// wall time of each call (std::chrono::steady_clock around track() alone, milliseconds) are
// written out.
//
// Usage: jaxvs_visp_mbt JOB.json OUT.json
//
// JOB.json (lengths in metres, poses T_co as 4x4 row-major lists, OpenCV/ViSP camera axes):
//   {
//     "model": "part.cao",                 // ViSP .cao model (benchmarks/visp_mbt.py write_cao)
//     "K": [fx, fy, cx, cy],               // pixels; the principal point is used as given
//     "untracked": ["occluder"],           // polygon names whose edges are not tracked
//                                          // (setUseEdgeTracking(name, false)); default none
//     "me": {"mask_size": 5, "mask_number": 180, "range": 10, "sample_step": 3,
//            "threshold": 10000, "mu1": 0.5, "mu2": 0.5},   // vpMe; these are the defaults
//     "near": 0.01, "far": 1.0,            // clipping distances, m (defaults)
//     "scanline": true,                    // scan-line visibility test (default true)
//     "track_calls": 1,                    // track() calls per image (default 1)
//     "fresh_tracker": false,              // a new tracker (and model load) per image
//     "dump_sites": false,                 // also write the moving-edge sites (debugging)
//     "images": [{"path": "000.png", "T_co": [[...], [...], [...], [...]]}, ...]
//   }
//
// OUT.json: {"visp_version": "3.5.0", "results": [one per image, in order:
//   {"T_co": final pose, "T_co_calls": pose after each call, "ms": time of each call,
//    "init_ms": time of initFromPose, "ok": no exception was thrown, "error": its message,
//    "n_features": moving-edge sites used by the last call (getNbPoints),
//    "residual_px": RMS of the last call's edge residuals times fx (getError, approximate),
//    "sites": with dump_sites, [u, v, state] of every moving-edge site of the tracked lines and
//             cylinders after the last call (state 0: kept, else a vpMeSite suppression reason)}]}
//
// The moving-edge (vpMe) defaults are those of ViSP's edge-tracker tutorial (mask size 5, 180
// masks, mu1 = mu2 = 0.5, ViSP 3.5's absolute likelihood threshold 10000) with a search range of
// 10 px and a sample step of 3 px (the tutorial's are 8 px and 4 px); vpMbEdgeTracker weights the edge residuals with Tukey's
// M-estimator (vpRobust). Exit status: 0 when the job ran (individual images may report
// ok = false), 2 on a bad job or an unreadable model or image.

#include <visp3/core/vpCameraParameters.h>
#include <visp3/core/vpConfig.h>
#include <visp3/core/vpHomogeneousMatrix.h>
#include <visp3/core/vpImage.h>
#include <visp3/core/vpPolygon3D.h>
#include <visp3/io/vpImageIo.h>
#include <visp3/mbt/vpMbEdgeTracker.h>
#include <visp3/mbt/vpMbtDistanceCylinder.h>
#include <visp3/mbt/vpMbtDistanceLine.h>
#include <visp3/me/vpMe.h>

#include <nlohmann/json.hpp>

#include <chrono>
#include <cmath>
#include <fstream>
#include <iostream>
#include <list>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

using json = nlohmann::json;

namespace {

struct Settings {
  std::string model;
  vpCameraParameters cam;
  std::vector<std::string> untracked;
  vpMe me;
  double near_m = 0.01;
  double far_m = 1.0;
  bool scanline = true;
  int track_calls = 1;
  bool fresh_tracker = false;
  bool dump_sites = false;
};

Settings parse(const json &job) {
  Settings s;
  s.model = job.at("model").get<std::string>();
  const auto K = job.at("K").get<std::vector<double>>();
  if (K.size() != 4) throw std::runtime_error("K must be [fx, fy, cx, cy]");
  // initPersProjWithoutDistortion(px, py, u0, v0): no rounding of the principal point.
  s.cam.initPersProjWithoutDistortion(K[0], K[1], K[2], K[3]);
  s.untracked = job.value("untracked", std::vector<std::string>{});
  const json me = job.value("me", json::object());
  s.me.setMaskSize(me.value("mask_size", 5u));
  s.me.setMaskNumber(me.value("mask_number", 180u));
  s.me.setRange(me.value("range", 10u));
  s.me.setSampleStep(me.value("sample_step", 3.0));
  s.me.setThreshold(me.value("threshold", 10000.0));
  s.me.setMu1(me.value("mu1", 0.5));
  s.me.setMu2(me.value("mu2", 0.5));
  s.near_m = job.value("near", 0.01);
  s.far_m = job.value("far", 1.0);
  s.scanline = job.value("scanline", true);
  s.track_calls = job.value("track_calls", 1);
  s.fresh_tracker = job.value("fresh_tracker", false);
  s.dump_sites = job.value("dump_sites", false);
  if (s.track_calls < 1) throw std::runtime_error("track_calls must be >= 1");
  if (!(0.0 < s.near_m && s.near_m < s.far_m)) throw std::runtime_error("need 0 < near < far");
  return s;
}

std::unique_ptr<vpMbEdgeTracker> make_tracker(const Settings &s) {
  auto t = std::make_unique<vpMbEdgeTracker>();
  t->setMovingEdge(s.me);
  t->setCameraParameters(s.cam);
  t->setNearClippingDistance(s.near_m);
  t->setFarClippingDistance(s.far_m);
  t->setClipping(vpPolygon3D::NEAR_CLIPPING | vpPolygon3D::FAR_CLIPPING);
  t->setScanLineVisibilityTest(s.scanline);
  t->setDisplayFeatures(false);
  t->loadModel(s.model);
  // loadModel re-creates the lines: the visibility, clipping and tracking flags go after it.
  t->setScanLineVisibilityTest(s.scanline);
  t->setNearClippingDistance(s.near_m);
  t->setFarClippingDistance(s.far_m);
  t->setClipping(vpPolygon3D::NEAR_CLIPPING | vpPolygon3D::FAR_CLIPPING);
  for (const auto &name : s.untracked) t->setUseEdgeTracking(name, false);
  return t;
}

vpHomogeneousMatrix to_pose(const json &m) {
  vpHomogeneousMatrix T;
  for (unsigned i = 0; i < 4; ++i)
    for (unsigned j = 0; j < 4; ++j) T[i][j] = m.at(i).at(j).get<double>();
  return T;
}

json from_pose(const vpHomogeneousMatrix &T) {
  json m = json::array();
  for (unsigned i = 0; i < 4; ++i) {
    json row = json::array();
    for (unsigned j = 0; j < 4; ++j) row.push_back(T[i][j]);
    m.push_back(row);
  }
  return m;
}

double ms_since(std::chrono::steady_clock::time_point t0) {
  return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
}

json run_one(vpMbEdgeTracker &tracker, const Settings &s, const json &item) {
  vpImage<unsigned char> I;
  vpImageIo::read(I, item.at("path").get<std::string>());  // RGB -> grey as ViSP converts it
  const vpHomogeneousMatrix start = to_pose(item.at("T_co"));
  json r = {{"ok", true}, {"error", ""}, {"ms", json::array()}, {"T_co_calls", json::array()}};
  auto t0 = std::chrono::steady_clock::now();
  try {
    tracker.initFromPose(I, start);
  } catch (const std::exception &e) {
    r["ok"] = false;
    r["error"] = std::string("initFromPose: ") + e.what();
  }
  r["init_ms"] = ms_since(t0);
  for (int k = 0; k < s.track_calls && r["ok"].get<bool>(); ++k) {
    t0 = std::chrono::steady_clock::now();
    try {
      tracker.track(I);
    } catch (const std::exception &e) {
      r["ok"] = false;
      r["error"] = std::string("track: ") + e.what();
    }
    r["ms"].push_back(ms_since(t0));
    r["T_co_calls"].push_back(from_pose(tracker.getPose()));
  }
  r["T_co"] = from_pose(r["T_co_calls"].empty() ? start : tracker.getPose());
  r["n_features"] = tracker.getNbPoints(0);
  const vpColVector err = tracker.getError();
  r["residual_px"] =
      err.size() ? std::sqrt(err.sumSquare() / err.size()) * s.cam.get_px() : std::nan("");
  if (s.dump_sites) {
    json sites = json::array();
    std::list<vpMbtDistanceLine *> lines;
    tracker.getLline(lines, 0);
    for (const auto *l : lines) {
      if (!l->isTracked()) continue;
      for (const auto *me : l->meline) {
        if (me == nullptr) continue;
        for (const auto &site : me->getMeList()) {
          const int state = static_cast<int>(site.getState());
          sites.push_back({site.get_jfloat(), site.get_ifloat(), state});
        }
      }
    }
    std::list<vpMbtDistanceCylinder *> cylinders;
    tracker.getLcylinder(cylinders, 0);
    for (const auto *c : cylinders) {
      if (!c->isTracked()) continue;
      for (const auto *me : {c->meline1, c->meline2}) {
        if (me == nullptr) continue;
        for (const auto &site : me->getMeList()) {
          const int state = static_cast<int>(site.getState());
          sites.push_back({site.get_jfloat(), site.get_ifloat(), state});
        }
      }
    }
    r["sites"] = sites;
  }
  return r;
}

}  // namespace

int main(int argc, char **argv) {
  if (argc != 3) {
    std::cerr << "usage: jaxvs_visp_mbt JOB.json OUT.json\n";
    return 2;
  }
  try {
    std::ifstream in(argv[1]);
    if (!in) throw std::runtime_error(std::string("cannot read ") + argv[1]);
    const json job = json::parse(in);
    const Settings s = parse(job);
    std::unique_ptr<vpMbEdgeTracker> tracker;
    json results = json::array();
    for (const auto &item : job.at("images")) {
      if (!tracker || s.fresh_tracker) tracker = make_tracker(s);
      results.push_back(run_one(*tracker, s, item));
    }
    std::ofstream out(argv[2]);
    const std::string version = std::to_string(VISP_VERSION_MAJOR) + "." +
                                std::to_string(VISP_VERSION_MINOR) + "." +
                                std::to_string(VISP_VERSION_PATCH);
    out << json{{"visp_version", version}, {"results", results}}.dump() << "\n";
    if (!out) throw std::runtime_error(std::string("cannot write ") + argv[2]);
  } catch (const std::exception &e) {
    std::cerr << "jaxvs_visp_mbt: " << e.what() << "\n";
    return 2;
  }
  return 0;
}
