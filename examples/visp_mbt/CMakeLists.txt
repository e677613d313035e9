# ViSP's model-based edge tracker (vpMbEdgeTracker) run on a batch of images from given start
# poses: the reference that benchmarks/visp_mbt.py compares jaxvs.edges.refine against.
#
#   sudo apt-get install libvisp-dev nlohmann-json3-dev cmake g++
#   cmake -S examples/visp_mbt -B build/visp_mbt && cmake --build build/visp_mbt
cmake_minimum_required(VERSION 3.16)
project(jaxvs_visp_mbt CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(VISP REQUIRED COMPONENTS visp_core visp_io visp_me visp_mbt)
find_package(nlohmann_json 3 REQUIRED)

# The executable is not called visp_mbt: ViSP's CMake package already has a target of that name.
add_executable(jaxvs_visp_mbt visp_mbt.cpp)
target_include_directories(jaxvs_visp_mbt PRIVATE ${VISP_INCLUDE_DIRS})
target_link_libraries(jaxvs_visp_mbt PRIVATE ${VISP_LIBRARIES} nlohmann_json::nlohmann_json)
