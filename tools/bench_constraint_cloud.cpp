// Benchmark of the constraint-cloud selection (the work ConstraintCloudNodelet does per frame):
// a half-resolution 1280x720 organized XYZRGB cloud (640x360, 10 % without depth) and an AC
// polygon covering about a fifth of the image. Prints median, p99 and max over many runs.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <limits>
#include <random>
#include <vector>

#include <sensor_msgs/point_cloud2_iterator.h>

#include "softtrack/polygon_select.h"

int main(int argc, char** argv)
{
  const int w = 640, h = 360, runs = argc > 1 ? std::atoi(argv[1]) : 500;
  sensor_msgs::PointCloud2 cloud;
  cloud.width = w;
  cloud.height = h;
  sensor_msgs::PointCloud2Modifier mod(cloud);
  mod.setPointCloud2FieldsByString(2, "xyz", "rgb");
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> uni(0.f, 1.f);
  sensor_msgs::PointCloud2Iterator<float> x(cloud, "x"), y(cloud, "y"), z(cloud, "z");
  for (int i = 0; i < w * h; ++i, ++x, ++y, ++z)
  {
    const bool hole = uni(rng) < 0.1f;
    const float nan = std::numeric_limits<float>::quiet_NaN();
    *x = hole ? nan : (i % w - 320) * 1e-4f;
    *y = hole ? nan : (i / w - 180) * 1e-4f;
    *z = hole ? nan : 0.08f;
  }
  std::vector<cv::Point2f> polygon;
  for (int k = 0; k < 24; ++k)  // an irregular 24-gon of radius ~ 95 px: ~ 20 % of the image
  {
    const float a = 2.f * static_cast<float>(M_PI) * k / 24.f, r = 95.f * (1.f + 0.15f * std::sin(3.f * a));
    polygon.emplace_back(320.f + 1.6f * r * std::cos(a), 180.f + r * std::sin(a));
  }
  std::vector<double> ms;
  size_t points = 0;
  for (int i = 0; i < runs; ++i)
  {
    const auto t0 = std::chrono::steady_clock::now();
    auto out = softtrack::selectInsidePolygon(cloud, polygon);
    auto boundary = softtrack::polygonOnSurface(cloud, polygon);
    ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
    points = out.width + boundary.size() * 0;
  }
  std::sort(ms.begin(), ms.end());
  std::printf("constraint cloud selection, %dx%d cloud, %zu points selected, %d runs: "
              "median %.3f ms, p99 %.3f ms, max %.3f ms\n",
              w, h, points, runs, ms[ms.size() / 2], ms[static_cast<size_t>(ms.size() * 0.99)], ms.back());
  return 0;
}
